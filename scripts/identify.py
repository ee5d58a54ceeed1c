"""Identify the bicycle design model (Pacejka tyre) from MuJoCo and write bicycle.toml.

The same as ``mjdrift identify``; the code is in mjdrift/cli/identify.py.
"""

import sys

from mjdrift.cli.identify import main

if __name__ == "__main__":
    sys.exit(main())
