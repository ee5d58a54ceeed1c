"""Time the calibration of a few primitives and check what it produced against a library.

    python scripts/calibration_timing.py --out DIR [--library LIB] [--compare LIB] NAME...

Calibrates the ideal primitives NAME (file names such as ``ccw_to_cw_r1.9_b-0.7_v1.5.json``;
``all``: every one) of LIB (default: the shipped ``primitives/``) with LIB's design model
and the packaged settings, in this process, one after the other, as ``mjdrift calibrate``
does in each worker. Writes each real primitive (accepted or not) to ``DIR/real/`` and
``DIR/timing.json``: per primitive the wall and CPU time (s; the CPU time depends less on
what else the machine runs), the rollouts (steps 2-4b) with their
time and the part of it spent bringing the car back to the switch (``fresh_s``).

``--compare LIB2`` then compares every written primitive with ``LIB2/real/NAME`` byte for
byte after setting the wall-clock fields (:data:`TIMING_FIELDS`) to 0 in both; exit 1 if any
differs. For an A/B of two checkouts run it with each on ``PYTHONPATH`` in turn (it reads
only what both have), alternating, on a machine whose load does not change in between.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

TIMING_FIELDS = frozenset({"solve_time_s", "wall_time_s"})  # wall-clock: differ run to run


def scrubbed(doc: Any) -> Any:
    """``doc`` with every :data:`TIMING_FIELDS` value set to 0."""
    if isinstance(doc, dict):
        return {k: 0 if k in TIMING_FIELDS else scrubbed(v) for k, v in doc.items()}
    if isinstance(doc, list):
        return [scrubbed(v) for v in doc]
    return doc


def same_but_timing(a: bytes, b: bytes) -> bool:
    """Two primitive files equal byte for byte once their wall-clock fields are 0 (the
    library writes compact JSON, which re-dumping the parsed document reproduces)."""
    def canonical(raw: bytes) -> str:
        return json.dumps(scrubbed(json.loads(raw)), separators=(",", ":"), allow_nan=False)

    return canonical(a) == canonical(b)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("names", nargs="+", help="ideal primitive file names, or all")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--library", type=Path, default=None,
                        help="library whose ideal set and design are calibrated "
                             "(default: the shipped one)")
    parser.add_argument("--compare", type=Path, default=None,
                        help="library whose real primitives the results must equal")
    args = parser.parse_args(argv)

    import mjdrift
    from mjdrift.params import load_params
    from mjdrift.primitives import calibration as cal
    from mjdrift.primitives import library as lib

    ideal = lib.load_library(args.library, "ideal")
    design = cal.Design.of_library(ideal.provenance)
    params, config = load_params(), cal.load_calibration_config()
    prims = {lib.primitive_filename(p).split("/", 1)[1]: p
             for d in ("ccw_to_cw", "cw_to_ccw") for p in ideal.primitives(d)}
    names = sorted(prims) if args.names == ["all"] else args.names
    unknown = [n for n in names if n not in prims]
    if unknown:
        parser.error(f"not in {ideal.directory}/ideal: {', '.join(unknown)}")

    # Counted by wrapping the rollout and the switch-state getter (present in every version).
    stats: dict[str, float] = {}
    rollout, fresh_sim = cal._rollout, cal.GuideOutcome.fresh_sim

    def timed(key: str, fn):
        def wrapper(*a, **k):
            t = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                stats[key + "_s"] += time.perf_counter() - t
                stats[key + "s"] += 1
        return wrapper

    cal._rollout = timed("rollout", rollout)
    cal.GuideOutcome.fresh_sim = timed("fresh", fresh_sim)
    print(f"mjdrift from {Path(mjdrift.__file__).parent}", file=sys.stderr)
    report: dict[str, Any] = {"mjdrift": str(Path(mjdrift.__file__).parent), "primitives": {}}
    for name in names:
        stats.update(rollout_s=0.0, rollouts=0, fresh_s=0.0, freshs=0)
        t, cpu = time.perf_counter(), time.process_time()
        res = cal.calibrate_primitive(prims[name], params, config, design=design)
        wall, cpu = time.perf_counter() - t, time.process_time() - cpu
        if res.real is not None:
            lib.save_primitive(args.out, res.real)
        entry = {"wall_s": wall, "cpu_s": cpu, "accepted": res.accepted,
                 "rollouts": stats["rollouts"], "rollout_s": stats["rollout_s"],
                 "fresh_s": stats["fresh_s"],
                 "per_rollout_s": stats["rollout_s"] / max(1, stats["rollouts"]),
                 "rescued": bool(res.info.get("guide_rescue"))}
        report["primitives"][name] = entry
        print(name, json.dumps(entry), flush=True)
    for key in ("wall_s", "cpu_s"):
        report["total_" + key] = sum(e[key] for e in report["primitives"].values())
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "timing.json").write_text(json.dumps(report, indent=1) + "\n")
    if args.compare is None:
        return 0
    differ = 0
    for name in names:
        mine, theirs = args.out / "real" / name, args.compare / "real" / name
        ok = mine.is_file() and theirs.is_file() and same_but_timing(mine.read_bytes(),
                                                                      theirs.read_bytes())
        differ += not ok
        print(f"{'same' if ok else 'DIFFERENT'}: {name}")
    print(f"{len(names) - differ} of {len(names)} identical to {args.compare} "
          f"(but for {', '.join(sorted(TIMING_FIELDS))})")
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
