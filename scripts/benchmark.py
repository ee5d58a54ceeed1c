"""Measure platform throughput and write it to a JSON file.

    python scripts/benchmark.py --out bench.json
"""

import argparse
import json
import sys
from pathlib import Path

from mjdrift.benchmark import run_benchmarks


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("benchmark.json"),
                        help="JSON file to write (default: benchmark.json)")
    args = parser.parse_args(argv)
    results = run_benchmarks()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    for key, value in results.items():
        if isinstance(value, float):
            print(f"{key:>30}: {value:,.3f}")
    print(f"written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
