"""The planner's additions measured, off one at a time from tuned and on one at a time from paper.

The same as ``mjdrift ablation``; the code is in mjdrift/cli/ablation.py.
"""

import sys

from mjdrift.cli.ablation import main

if __name__ == "__main__":
    sys.exit(main())
