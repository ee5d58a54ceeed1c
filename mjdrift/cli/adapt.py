"""``mjdrift run ... --adapt [--overlay DIR]``: the run's side of the online adaptation
(:mod:`mjdrift.control.adaptation`).

Before the run: the overlay DIR is validated (an overlay of this run's library, every file
checked as a library's) and loaded, or a new one is started when DIR does not exist yet
(without ``--overlay``: ``<out>/overlay``). After the run: the queued bookkeeping is finished,
the overlay (its earlier flips and those admitted now, capped per cell) written back to DIR
with this run added to its provenance, and ``<out>/adaptation.json`` lists every recorded flip
with its verdict, landing gap and the wheel-speed correction.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mjdrift.cli import UsageError
from mjdrift.files import atomic_write, json_ready

ADAPTATION_JSON = "adaptation.json"


@dataclass
class AdaptRun:
    """What ``--adapt`` carries through one run."""

    library: Path
    overlay_dir: Path | None  # None: <out>/overlay
    overlay: Any = None  # mjdrift.primitives.overlay.Overlay (loaded or new)
    config: Any = None  # AdaptationConfig
    run_info: dict[str, Any] = field(default_factory=dict)
    adapters: list = field(default_factory=list)

    def attach(self, driver) -> None:
        """``controllers.make(on_driver=...)``: give the planner its adapter."""
        from mjdrift.control.adaptation import attach

        self.adapters.append(attach(driver, self.library, self.config, self.overlay,
                                    self.run_info))


def check_adapt_options(args) -> None:
    """--overlay needs --adapt and the planner (UsageError naming the option)."""
    if args.overlay is not None and not args.adapt:
        raise UsageError("--overlay is for --adapt")
    if args.adapt and args.controller != "planner":
        raise UsageError("--adapt is for --controller planner")
    if args.overlay is not None and os.path.lexists(args.overlay) and not args.overlay.is_dir():
        raise UsageError(f"--overlay: {args.overlay} is not a directory")


def prepare(args, argv: list[str], prog: str) -> AdaptRun:
    """Load the settings and the overlay (raises LibraryError / ParameterError naming the
    problem: the run refuses before it starts)."""
    from mjdrift.control.adaptation import load_adaptation_config
    from mjdrift.primitives import library as lib
    from mjdrift.primitives.overlay import Overlay, OverlayError, load_overlay, manifest_sha256

    library = Path(args.library) if args.library is not None else lib.DEFAULT_DIR
    config = load_adaptation_config()
    base = lib.load_library(library, "real")
    directory = args.overlay
    if directory is not None and directory.is_dir() and any(directory.iterdir()):
        if not (directory / lib.MANIFEST).exists():
            raise OverlayError(f"--overlay {directory}: not an overlay (no manifest.json, "
                               f"and not empty); pass an overlay written by `mjdrift run --adapt`, "
                               f"or a new folder")
        overlay = load_overlay(directory, library, base)
    else:
        overlay = Overlay(library.resolve(), manifest_sha256(library))
    kept = {k: overlay.car[k] for k in ("grip_ratio", "omega_offset") if k in overlay.car}
    overlay.car = {**kept, "friction_scale": args.friction_scale, "delay_ms": args.delay_ms,
                   "sensing": args.sensing or ("degraded" if args.noise else None),
                   "seed": args.seed}
    run_info = {"command_line": [*prog.split(), *argv],
                "started_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")}
    return AdaptRun(library, directory, overlay, config, run_info)


def finish(adapt: AdaptRun, out: Path) -> str:
    """Write the overlay and adaptation.json; the line the run prints."""
    from mjdrift.primitives.overlay import save_overlay

    if not adapt.adapters:
        return "adaptation: no multi-circle planner ran (nothing recorded)"
    adapter = adapt.adapters[-1]
    adapter.finish()
    summary = adapter.summary()
    directory = adapt.overlay_dir if adapt.overlay_dir is not None else out / "overlay"
    adapt.overlay.car["grip_ratio"] = summary["grip_ratio"]
    adapt.overlay.car["omega_offset"] = summary["omega_offset"]
    adapt.overlay.runs.append(dict(adapt.run_info, recorded=summary["recorded"],
                                   admitted=summary["admitted"]))
    save_overlay(adapt.overlay, directory)
    summary["overlay_dir"] = str(directory)
    atomic_write(out / ADAPTATION_JSON,
                 (json.dumps(json_ready(summary), indent=1) + "\n").encode())
    offsets = ", ".join(f"{d} {v:+.1f}" for d, v in summary["omega_offset"].items())
    return (f"adaptation: {summary['recorded']} flips recorded, {summary['admitted']} "
            f"admitted ({summary['overlay_entries']} in the overlay), "
            f"{summary['references_averaged']} tracked with the overlay's flips averaged in, "
            f"wheel-speed correction "
            f"{offsets} rad/s; overlay -> {directory}")
