"""Diagnostic: run one service module under cProfile (main thread only) and dump the stats at exit.

    python -m bench.profiled OUT.prof services.fusion --model ... (the service's own arguments)

The Zenoh callbacks run on Zenoh's threads and are not in the profile: it shows what the service's
main thread spends per step (decode, library, encode, loop). ``bench.distributed --profile DIR``
starts plant, sensors and fusion this way; read the files with ``python -m pstats``.
"""

from __future__ import annotations

import cProfile
import runpy
import sys


def main() -> int:
    if len(sys.argv) < 3:
        print(__doc__, file=sys.stderr)
        return 2
    out, module, *rest = sys.argv[1:]
    sys.argv = [module, *rest]
    prof = cProfile.Profile()
    code: object = 0
    prof.enable()
    try:
        runpy.run_module(module, run_name="__main__", alter_sys=True)
    except SystemExit as exc:
        code = exc.code
    finally:
        prof.disable()
        prof.dump_stats(out)
    return code if isinstance(code, int) else 0 if code is None else 1


if __name__ == "__main__":
    raise SystemExit(main())
