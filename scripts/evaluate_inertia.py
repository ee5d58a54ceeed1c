"""One inertia drift from N random sustained-drift states, for each reference method.

The same as ``mjdrift evaluate``; the code is in mjdrift/cli/evaluate.py.
"""

import sys

from mjdrift.cli.evaluate import main

if __name__ == "__main__":
    sys.exit(main())
