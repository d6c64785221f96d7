import sys

from .run import main

if __name__ == "__main__":   # guarded: the --jobs workers are spawned processes that import this module
    sys.exit(main())
