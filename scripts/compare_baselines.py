"""Compare the primitive planner with the two baselines on the 8-shape.

The same as ``mjdrift compare``; the code is in mjdrift/cli/compare.py.
"""

import sys

from mjdrift.cli.compare import main

if __name__ == "__main__":
    sys.exit(main())
