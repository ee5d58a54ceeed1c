"""Measure platform throughput and write it to a JSON file.

The same as ``mjdrift benchmark``; the code is in mjdrift/cli/benchmark.py.
"""

import sys

from mjdrift.cli.benchmark import main

if __name__ == "__main__":
    sys.exit(main())
