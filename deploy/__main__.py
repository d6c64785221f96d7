"""``python -m deploy``: the compose-like launcher's command line (see ``deploy.launcher``)."""

import sys

from deploy.launcher import main

if __name__ == "__main__":
    sys.exit(main())
