"""Monte-Carlo robustness sweep on Dask: hundreds to thousands of runs over a spread of grips,
delays, pose noise, start states and task placements.

Usage::

    mjdrift sweep [--config SWEEP.toml] [--runs N] [--seed S] [--out DIR] [--overwrite]
                  [--scheduler ADDRESS | --workers N] [--quiet]

(``python scripts/sweep.py ...`` and ``python -m mjdrift.cli.sweep ...`` are the same.)

The sweep file (format in :mod:`mjdrift.analysis.sweep_config`; default
``mjdrift/config/sweeps/default.toml``: 200 runs of figure8, 5 laps, friction x U[0.95, 1.05],
delay U[10, 40] ms, `mocap` sensing on every run) says what to run and what to sample;
sample i depends only on (seed, i). The runs go to a Dask cluster: by default a LocalCluster
with one worker process per core (``--workers N`` to choose), or the cluster of an existing
scheduler (``--scheduler tcp://HOST:PORT``). Every worker keeps its platform, library and
compiled kernels warm across runs. Each run is one line of ``DIR/results.jsonl`` as soon as
it is done (default ``DIR``: ``runs/sweep-<config name>``); run the same command again to
resume an interrupted sweep (finished samples are skipped). At the end ``DIR/report.md``
(success rate with its Wilson 95 % interval, overall and per parameter bin; the failures),
``success.png`` and ``landing.png``. A sweep file's ``[params]`` table (``SECTION.KEY =
value``, as ``mjdrift run --set``) overrides params.toml for every run. A sweep file's
``[[grid]]`` maps (``--config envelope``: actuator delay x pose-noise scale, and friction
scale x delay, for the planner) run every cell of each map a few times; the report then
tabulates the success per cell and draws the heat maps ``envelope.png`` instead of the
per-bin figures. ``--config NAME`` without a file of that name is the shipped
``mjdrift/config/sweeps/NAME.toml``.

``DIR`` is checked before any work (:class:`SweepFolder`, shared with ``mjdrift robustness``
and ``mjdrift ablation``): a folder holding the same sweep is resumed, one holding another
sweep's outputs (its ``sweep.json`` records another config) or another command's is refused
(one line, exit 2); ``--overwrite`` deletes a sweep's outputs there first (results, manifest,
report, figures, the runs' folders) and starts afresh. While the sweep writes, ``DIR`` is
locked (``.mjdrift.lock``): a second process on it is refused. SIGINT / SIGTERM stop it
(exit 130 / 143, one line saying how many runs are saved and that the same command resumes);
the Dask workers are shut down first, none is left behind.

Exit status: 0 when the success rate meets the config's goal, 1 when it does not, 2 for bad
input (a one-line message naming the option or the config key), 130 / 143 when interrupted.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from mjdrift import interrupts
from mjdrift.cli import (
    OneLineParser,
    UsageError,
    add_cluster_options,
    check_cluster_options,
    guard,
    main_guarded,
)

PROG = "sweep.py"  # the name in messages when not run as `mjdrift sweep`
EXIT_MET, EXIT_SHORT, EXIT_BAD_INPUT, EXIT_INTERRUPTED = 0, 1, 2, 130


class SweepFolder(guard.OutputFolder):
    """The output folder of a sweep (``mjdrift sweep``, ``robustness``, ``ablation``): the
    same sweep there is resumed, another sweep's outputs (sweep.json records another config:
    :func:`mjdrift.analysis.sweep.sweep_difference`) are refused unless ``overwrite``, which
    deletes them first (the runs' folders too, named by the rows of results.jsonl)."""

    def __init__(self, path: str | Path, config, *, overwrite: bool = False,
                 option: str = "--out"):
        super().__init__("sweep", path, option=option, overwrite=overwrite)
        self.config = config

    def _run_folders(self) -> list[str]:
        """The folders of the runs with a row (``name`` or ``variant/case``: its first
        part), those that exist as plain sub-folders."""
        from mjdrift.analysis.sweep import RESULTS

        names = set()
        try:
            lines = (self.path / RESULTS).read_text(errors="replace").splitlines()
        except OSError:
            return []
        for line in lines:
            try:
                name = str(json.loads(line)["name"]).split("/")[0]
            except (ValueError, KeyError, TypeError):
                continue
            if name and guard.safe_name(name) == name and (self.path / name).is_dir() \
                    and not (self.path / name).is_symlink():
                names.add(name)
        return sorted(names)

    def earlier_outputs(self) -> list[str]:
        self.outputs = (*guard.OUTPUTS["sweep"], *(f"{n}/" for n in self._run_folders()))
        return super().earlier_outputs()

    def _refuse_earlier(self) -> None:
        super()._refuse_earlier()  # another command's outputs: refused
        if self.overwrite:
            return
        from mjdrift.analysis.sweep import MANIFEST, sweep_difference

        manifest = self.path / MANIFEST
        if not manifest.is_file():
            return  # nothing recorded (the rows are checked against the samples)
        try:
            recorded = json.loads(manifest.read_text()).get("config")
        except (OSError, ValueError, AttributeError):
            raise UsageError(f"{self.option} {self.path}: {MANIFEST} is not a sweep manifest; "
                             f"pass --overwrite to replace the outputs there, or choose "
                             f"another folder") from None
        differs = sweep_difference(self.config, recorded)
        if differs is not None:
            name = recorded.get("name", "?") if isinstance(recorded, dict) else "?"
            source = recorded.get("source", "?") if isinstance(recorded, dict) else "?"
            raise UsageError(f"{self.option} {self.path} holds the outputs of another sweep "
                             f"(`{name}` from {source}; its {differs} differs); pass "
                             f"--overwrite to replace them, or choose another folder")


def saved_runs(out: Path) -> int:
    """The rows in ``out/results.jsonl`` (0 if none or unreadable)."""
    from mjdrift.analysis.sweep import RESULTS, ResultsFile, SweepError

    try:
        return len(ResultsFile(out / RESULTS).read())
    except (OSError, SweepError):
        return 0


def interrupted(prog: str, out: Path, exc: BaseException) -> int:
    """The one line of an interrupted sweep (its rows are kept: the same command resumes);
    returns the exit status (130 / 143)."""
    from mjdrift.analysis.sweep import RESULTS

    name = interrupts.signal_name(getattr(exc, "signum", None))
    print(f"{prog}: interrupted by {name}: {saved_runs(out)} finished run(s) saved in "
          f"{out / RESULTS}; run the same command again to resume", file=sys.stderr)
    return interrupts.exit_status(exc)


def build_parser(prog: str = PROG) -> argparse.ArgumentParser:
    p = OneLineParser(prog=prog, description=__doc__.split("\n\n")[0])
    p.add_argument("--config", type=Path, default=None, metavar="SWEEP.toml",
                   help="sweep file, or the name of a shipped one (default, robustness, "
                        "ablation, envelope, heldout; default: default, the 200-run sweep)")
    p.add_argument("--runs", type=int, default=None, metavar="N",
                   help="number of samples (default: the config's)")
    p.add_argument("--seed", type=int, default=None, metavar="S",
                   help="sweep seed: sample i is drawn from (S, i) (default: the config's)")
    p.add_argument("--out", type=guard.path_arg, default=None, metavar="DIR",
                   help="output folder (default runs/sweep-<config name>); one holding the "
                        "same sweep resumes")
    p.add_argument("--overwrite", action="store_true",
                   help="delete a sweep's outputs in --out first and start afresh (without "
                        "it the same sweep there is resumed, another one refused)")
    add_cluster_options(p, quiet_help="no progress bar, no summary")
    return p


def check_options(args: argparse.Namespace) -> None:
    if args.runs is not None and args.runs < 1:
        raise UsageError(f"--runs must be >= 1, got {args.runs}")
    if args.seed is not None and args.seed < 0:
        raise UsageError(f"--seed must be >= 0, got {args.seed}")
    check_cluster_options(args)


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    return main_guarded(_main, argv, prog, "; nothing written",
                        resume="run the same command again to resume")


def _main(argv: list[str] | None, prog: str) -> int:
    from mjdrift.analysis.sweep_config import SweepConfigError, load_sweep_config

    argv = sys.argv[1:] if argv is None else argv
    try:
        args = build_parser(prog).parse_args(argv)
        check_options(args)
        config = load_sweep_config(args.config).with_overrides(args.runs, args.seed)
        out = args.out if args.out is not None else Path("runs") / f"sweep-{config.name}"
        folder = SweepFolder(out, config, overwrite=args.overwrite)
        folder.check()
    except (UsageError, SweepConfigError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT

    from mjdrift.analysis.sweep import SweepError, run_sweep, wilson, write_report

    progress = not args.quiet  # one update per finished run: readable in a log too
    try:
        with folder:  # created, locked; with --overwrite the earlier outputs deleted
            outcome = run_sweep(config, out, scheduler=args.scheduler, workers=args.workers,
                                progress=progress)
            with interrupts.deferred():  # the report and its figures whole
                report = write_report(config, outcome.rows, out)
    except (UsageError, SweepError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt as exc:
        return interrupted(prog, out, exc)
    rows = outcome.rows
    ok = sum(r.success for r in rows)
    low, high = wilson(ok, len(rows))
    rate = ok / len(rows)
    if not args.quiet:
        s = outcome.session
        speed = "" if s.runs_per_minute is None else f", {s.runs_per_minute:.1f} runs/min"
        print(f"{config.name}: {s.runs} runs in {s.wall_time_s:.0f} s on {s.workers} workers "
              f"({s.scheduler}){speed}; {s.skipped} already done")
        print(f"success {ok}/{len(rows)} = {100 * rate:.1f} % (Wilson 95 % "
              f"{100 * low:.1f}-{100 * high:.1f} %), goal {100 * config.goal:.0f} %; "
              f"report {report}")
    return EXIT_MET if rate >= config.goal else EXIT_SHORT


if __name__ == "__main__":
    sys.exit(main(prog="python -m mjdrift.cli.sweep"))
