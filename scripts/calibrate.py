"""Rebuild the inertia-drift primitive library for the car, and the lookup table.

The same as ``mjdrift calibrate``; the code is in mjdrift/cli/calibrate.py.
"""

import sys

from mjdrift.cli.calibrate import main

if __name__ == "__main__":
    sys.exit(main())
