"""Run the consecutive-drift target and robustness runs of the planner and tabulate them.

The same as ``mjdrift robustness``; the code is in mjdrift/cli/robustness.py.
"""

import sys

from mjdrift.cli.robustness import main

if __name__ == "__main__":
    sys.exit(main())
