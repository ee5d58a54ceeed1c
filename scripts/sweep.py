"""Monte-Carlo robustness sweep on Dask (LocalCluster or a scheduler address).

The same as ``mjdrift sweep``; the code is in mjdrift/cli/sweep.py.
"""

import sys

from mjdrift.cli.sweep import main

if __name__ == "__main__":
    sys.exit(main())
