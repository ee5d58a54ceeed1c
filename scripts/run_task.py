"""Run a drift task in MuJoCo and write its summary, log, figures and (optionally) video.

The same as ``mjdrift run``; the code is in mjdrift/cli/run.py.
"""

import sys

from mjdrift.cli.run import main

if __name__ == "__main__":
    sys.exit(main())
