"""The ``cmax`` console command: :func:`scripts.cli.main`, with a Ctrl-C during start-up (the imports of
numba, h5py, torch, ... take a second or more) answered as one later is: a line and status 130, not a
traceback."""

from __future__ import annotations

import sys


def main() -> int:
    try:
        from scripts.cli import main as cli_main
    except KeyboardInterrupt:
        print("cmax: interrupted while starting; nothing was written", file=sys.stderr)
        return 130
    return cli_main()


if __name__ == "__main__":
    sys.exit(main())
