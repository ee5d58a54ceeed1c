"""Monte-Carlo robustness sweeps on Dask: many runs of the planner (or a baseline) over a
spread of grips, delays, pose noise, start states and task placements.

The samples come from a sweep file (:mod:`mjdrift.analysis.sweep_config`). :func:`run_sweep` runs
them on a ``dask.distributed`` cluster: a :class:`~distributed.LocalCluster` with one worker
process per core (one thread each) by default, or the cluster behind a scheduler address.
Every worker process keeps what a run needs warm across the runs it gets (module caches
here: the controller with its loaded primitive set per (controller, library, reference), the
tasks, the parameters; :mod:`mjdrift.sim.physics` caches the compiled platforms and numba its
kernels), so a run costs its simulation only, not a process start, the imports, the
compilation and the library load.

Each run becomes one :class:`Row` (sample index and parameters, :class:`RunMetrics` from its
summary, the success judgement and why not, wall time) appended as one JSON line to
``DIR/results.jsonl`` as soon as it is done. A sweep started again on the same ``DIR``
skips the samples that already have a row (so an interrupted sweep resumes where it stopped;
a run that raised before it had a summary is tried again), and refuses rows drawn from
another config or seed. :func:`write_report` writes
``report.md`` (success rate with its Wilson 95 % interval overall and per parameter bin, the
failures) and the figures ``success.png`` and ``landing.png``; for a sweep of ``[[grid]]``
maps the success per cell and the heat maps ``envelope.png`` instead
(:mod:`mjdrift.analysis.envelope`).

Success (:func:`judge`): the run is ``bounded`` AND its lap-to-lap growth is within the limit
(``summary["growth"]["within"]``, the trend rule of :func:`mjdrift.analysis.metrics.growth`;
runs of one lap have no growth to judge) AND every
transition (inertia drift) settled AND the car stayed in the task's box
(``summary["confined"]["within_box"]``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import json
import logging
import math
import os
import statistics
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mjdrift import interrupts
from mjdrift.analysis.envelope import FIGURE, fixed_text, markdown, plot_envelope
from mjdrift.analysis.sweep_config import (
    NOMINAL,
    Sample,
    SweepConfig,
    overrides_text,
)
from mjdrift.files import atomic_write, json_ready, package_version

RESULTS = "results.jsonl"
MANIFEST = "sweep.json"
LOCK = "sweep.lock"
REPORT = "report.md"
Z95 = 1.959963984540054  # two-sided 95 % standard normal quantile
SUCCESS_RULE = (
    "the run is bounded (no failure, settled errors and every lap within metrics.toml "
    "[bounds]) AND its lap-to-lap growth is within the limit (summary growth.within: per "
    "error, the Theil-Sen trend of the comparable laps' p90 of |e| rises from the first to "
    "the last of them by at most (limit - 1) x its start + slack, metrics.toml [growth]; a "
    "one-lap run has no growth to judge) AND every transition (inertia drift) settled on "
    "the next circle AND the car stayed inside the task's box (confined.within_box: the "
    "circles' bounding box grown by 0.5 m). A run that stopped early (time limit, "
    "simulation failure) or raised an error is a failure.")


class SweepError(RuntimeError):
    """A sweep that cannot go on: one line saying why (unreachable scheduler, an output
    folder holding another sweep's rows)."""


# --- rows -------------------------------------------------------------------------------------

@dataclass(frozen=True)
class RunMetrics:
    """The summary metrics of one run that a sweep keeps (m, rad, s)."""

    bounded: bool
    growth_within: bool | None  # None: not judged (fewer than two comparable laps)
    transitions_attempted: int
    transitions_settled: int
    within_box: bool
    laps_completed: int
    laps_requested: int
    max_e_pos_m: float | None  # settled window maxima
    max_e_slip_rad: float | None
    max_e_dir_rad: float | None
    rms_e_pos_m: float | None
    growth_e_pos: float | None  # growth ratio: the fitted trend's last / first comparable lap
    growth_e_slip: float | None
    growth_e_dir: float | None
    landing_e_pos_max_m: float | None  # |e_pos| at each landing (summary "landing")
    landing_e_pos_mean_m: float | None
    landing_e_slip_max_rad: float | None
    max_distance_to_circles_m: float | None
    entry_time_s: float | None
    sim_time_s: float
    off_circle_p99_m: float | None = None  # the path after the entry (summary "off_circle")
    off_circle_sustained_p99_m: float | None = None  # its sustained-drift samples alone

    @classmethod
    def from_summary(cls, summary) -> RunMetrics:
        """From a run's summary (:class:`~mjdrift.analysis.runner.Summary` or summary.json's
        dict)."""
        settled, confined = summary["settled"], summary["confined"]
        growth = summary.get("growth") or {}

        def ratio(name):
            g = growth.get(name)
            return _finite(g.get("ratio")) if isinstance(g, dict) else None

        landing = summary.get("landing") or {}
        off = summary.get("off_circle") or {}
        within = growth.get("within") if growth else None
        return cls(
            bounded=bool(summary["bounded"]),
            growth_within=None if within is None else bool(within),
            transitions_attempted=int(summary["transitions_attempted"]),
            transitions_settled=int(summary["transitions_succeeded"]),
            within_box=bool(confined["within_box"]),
            laps_completed=int(summary["laps_completed"]),
            laps_requested=int(summary["laps_requested"]),
            max_e_pos_m=_finite(settled.get("max_abs_e_pos")),
            max_e_slip_rad=_finite(settled.get("max_abs_e_slip")),
            max_e_dir_rad=_finite(settled.get("max_abs_e_dir")),
            rms_e_pos_m=_finite(settled.get("rms_e_pos")),
            growth_e_pos=ratio("e_pos"), growth_e_slip=ratio("e_slip"),
            growth_e_dir=ratio("e_dir"),
            landing_e_pos_max_m=_finite(landing.get("worst_e_pos")),
            landing_e_pos_mean_m=_finite(landing.get("mean_e_pos")),
            landing_e_slip_max_rad=_finite(landing.get("worst_e_slip")),
            max_distance_to_circles_m=_finite(confined.get("max_distance_to_circles_m")),
            off_circle_p99_m=_finite(off.get("p99_m")),
            off_circle_sustained_p99_m=_finite(
                (off.get("by_mode", {}).get("sustained") or {}).get("p99_m")),
            entry_time_s=_finite(summary.get("entry_time_s")),
            sim_time_s=float(summary["sim_time_s"]))


def _finite(value: Any) -> float | None:
    if value is None or isinstance(value, bool):
        return None
    value = float(value)
    return value if math.isfinite(value) else None


def judge(metrics: RunMetrics | None, failure: str | None) -> tuple[bool, str | None]:
    """(success, why not) of a run by :data:`SUCCESS_RULE`."""
    reasons = []
    if failure:
        reasons.append(failure)
    if metrics is None:
        return False, "; ".join(reasons) or "no metrics"
    if not metrics.bounded and not failure:
        reasons.append("not bounded (settled errors beyond metrics.toml [bounds])")
    if metrics.laps_requested >= 2 and metrics.growth_within is not True:
        reasons.append("lap-to-lap growth beyond the limit" if metrics.growth_within is False
                       else "lap-to-lap growth not judged (fewer than two complete laps)")
    unsettled = metrics.transitions_attempted - metrics.transitions_settled
    if unsettled > 0:
        reasons.append(f"{unsettled} of {metrics.transitions_attempted} transitions did not "
                       f"settle")
    if not metrics.within_box:
        reasons.append("left the task's box")
    return not reasons, "; ".join(reasons) or None


@dataclass(frozen=True)
class Row:
    """One run of a sweep (one line of results.jsonl)."""

    index: int
    name: str
    params: Sample
    success: bool
    reason: str | None  # why it is not a success (None for a success)
    failure: str | None  # the run's own failure (summary.failure) or the error it raised
    metrics: RunMetrics | None  # None when the run raised before it had a summary
    wall_time_s: float

    def to_dict(self) -> dict[str, Any]:
        return json_ready({
            "index": self.index, "name": self.name, "params": self.params.to_dict(),
            "success": self.success, "reason": self.reason, "failure": self.failure,
            "metrics": None if self.metrics is None else dataclasses.asdict(self.metrics),
            "wall_time_s": self.wall_time_s})

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), allow_nan=False, separators=(",", ":"))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Row:
        metrics = data.get("metrics")
        return cls(index=int(data["index"]), name=str(data["name"]),
                   params=Sample.from_dict(data["params"]), success=bool(data["success"]),
                   reason=data.get("reason"), failure=data.get("failure"),
                   metrics=None if metrics is None else RunMetrics(**metrics),
                   wall_time_s=float(data["wall_time_s"]))

    def without_wall_time(self) -> dict[str, Any]:
        """The row's content that a repeated run must reproduce exactly."""
        out = self.to_dict()
        out.pop("wall_time_s")
        return out


def error_row(sample: Sample, failure: str, wall_time: float = 0.0) -> Row:
    success, reason = judge(None, failure)
    return Row(sample.index, sample.name, sample, success, reason, failure, None, wall_time)


class ResultsFile:
    """``results.jsonl``: one :class:`Row` per line, appended and flushed run by run."""

    def __init__(self, path: str | Path):
        self.path = Path(path)

    def read(self) -> dict[int, Row]:
        """The rows there by sample index. A last line cut short by an interrupted write is
        dropped (and cut off the file, so the next append starts a clean line)."""
        if not self.path.is_file():
            return {}
        data = self.path.read_bytes()
        if data and not data.endswith(b"\n"):
            data = data[: data.rfind(b"\n") + 1]
            with self.path.open("r+b") as fh:
                fh.truncate(len(data))
        rows = {}
        for number, line in enumerate(data.decode().splitlines(), 1):
            if not line.strip():
                continue
            try:
                row = Row.from_dict(json.loads(line))
            except (ValueError, KeyError, TypeError) as exc:
                raise SweepError(f"{self.path}:{number}: not a sweep row ({exc}); move the "
                                 "file away to start afresh") from None
            rows[row.index] = row
        return rows

    def append(self, row: Row) -> None:
        with self.path.open("a") as fh:
            fh.write(row.to_json() + "\n")
            fh.flush()
            os.fsync(fh.fileno())


# --- the worker side --------------------------------------------------------------------------

_WARM: dict[tuple, Any] = {}  # per worker process: controllers, tasks, parameter files


def _cached(key: tuple, build: Callable[[], Any]) -> Any:
    if key not in _WARM:
        _WARM[key] = build()
    return _WARM[key]


def library_dir(library: str) -> Path | None:
    """A sample's library as a folder (None: the shipped default, as the run command's)."""
    if library == NOMINAL:
        return None
    path = Path(library)
    if path.is_absolute():
        return path
    from mjdrift.resources import shipped_library_dir

    return shipped_library_dir() / library


def sample_params(sample: Sample):
    """The platform parameters of a sample's run: params.toml with its planner variant's
    overlay and then its overrides (the sweep file's [params], the case's)."""
    from mjdrift.control.planner_variants import variant_overlay
    from mjdrift.params import load_params, merge_overlays

    return load_params(overlay=merge_overlays(variant_overlay(sample.planner),
                                               sample.overrides))


def sample_sensing(sample: Sample):
    """The sensing of a sample's run: its profile's name, or with a ``noise_scale`` other
    than 1 the profile with its pose noise std (position and yaw) times that, named
    ``NAME*SCALE`` (summary.json's ``config.sensing`` records the values)."""
    if sample.noise_scale == 1.0:
        return sample.sensing
    from mjdrift.sensing import profile

    base = profile(sample.sensing)
    if not base.estimated:
        raise ValueError(f"noise_scale {sample.noise_scale:g} with sensing {base.name!r} "
                         f"(the true state, no pose noise to scale)")
    return dataclasses.replace(base, name=f"{base.name}*{sample.noise_scale:g}",
                               pos_noise_std=base.pos_noise_std * sample.noise_scale,
                               yaw_noise_std=base.yaw_noise_std * sample.noise_scale)


def run_sample(sample: Sample, save_dir: str | None = None) -> Row:
    """Run one sample in this process (a Dask task) and judge it; never raises: an error is
    the row's failure. With ``save_dir`` the run's folder ``save_dir/<name>/`` is written
    (summary.json, log, figures)."""
    t0 = time.perf_counter()
    try:
        import mjdrift.control.controllers as controllers
        from mjdrift.analysis.runner import run
        from mjdrift.control.environment import make_environment
        from mjdrift.run_settings import load_metrics_config
        from mjdrift.sim.physics import Perturbation
        from mjdrift.tasks import load_task

        task = _cached(("task", sample.task), lambda: load_task(sample.task))
        if sample.rotation_deg or any(sample.translation_m):
            task = task.transform(math.radians(sample.rotation_deg), sample.translation_m)
        library = library_dir(sample.library)
        controller = _cached(
            ("controller", sample.controller, sample.library, sample.reference),
            lambda: controllers.make(sample.controller, library=library,
                                     reference=sample.reference, preload=True))
        params = _cached(
            ("params", sample.planner, json.dumps(sample.overrides, sort_keys=True)),
            lambda: sample_params(sample))
        settings = _cached(("metrics",), load_metrics_config)
        delay = None if sample.delay_ms is None else sample.delay_ms / 1000.0
        env = make_environment(task, Perturbation(sample.friction_scale, delay),
                               noise=sample.noise, seed=sample.seed, start=sample.start,
                               params=params, settings=settings,
                               sensing=sample_sensing(sample))
        episode = run(env, controller, laps=sample.laps, max_time=sample.max_time_s,
                      command_line=["mjdrift", "sweep", f"sample {sample.index}"])
        metrics = RunMetrics.from_summary(episode.summary)
        failure = episode.summary.failure
        if save_dir is not None:
            episode.save(Path(save_dir) / sample.name)
    except Exception as exc:  # a run that cannot even be set up is a row, not a crash
        return error_row(sample, f"error: {type(exc).__name__}: {exc}",
                         time.perf_counter() - t0)
    success, reason = judge(metrics, failure)
    return Row(sample.index, sample.name, sample, success, reason, failure, metrics,
               time.perf_counter() - t0)


# --- execution --------------------------------------------------------------------------------

@dataclass(frozen=True)
class Session:
    """One invocation of a sweep: what it ran, where and how fast."""

    started: str
    scheduler: str  # "LocalCluster" or the scheduler's address
    workers: int
    runs: int  # rows produced by this session
    skipped: int  # rows that were already there
    wall_time_s: float

    @property
    def runs_per_minute(self) -> float | None:
        return 60.0 * self.runs / self.wall_time_s if self.runs and self.wall_time_s else None


@dataclass(frozen=True)
class SweepOutcome:
    rows: list[Row]  # one per sample, by index
    session: Session


def check_resumable(existing: dict[int, Row], samples: Sequence[Sample], path: Path) -> None:
    """Every row already there for one of ``samples`` must hold that sample's parameters."""
    for sample in samples:
        row = existing.get(sample.index)
        if row is not None and row.params != sample:
            raise SweepError(f"{path}: row {sample.index} was drawn from another config or "
                             f"seed ({row.params.name}: {row.params.to_dict()} here, "
                             f"{sample.to_dict()} now); use another --out (or --overwrite "
                             f"to start afresh)")


def cores() -> int:
    """The cores this process may run on (its CPU affinity; else the machine's count)."""
    try:
        return len(os.sched_getaffinity(0)) or 1
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _connect(scheduler: str | None, workers: int | None):
    """(client, cluster or None, worker count) for a scheduler address or a new
    LocalCluster of ``workers`` processes (default: one per core), one thread each."""
    from distributed import Client, LocalCluster

    if scheduler is not None:
        try:
            client = Client(scheduler, timeout="20s")
        except (OSError, TimeoutError) as exc:
            raise SweepError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from None
        try:
            client.wait_for_workers(1, timeout=60)
        except TimeoutError:
            client.close()
            raise SweepError(f"the Dask scheduler at {scheduler} has no workers") from None
        return client, None, len(client.nthreads())
    n = workers or cores()
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                           host="127.0.0.1", dashboard_address="127.0.0.1:0",
                           silence_logs=logging.ERROR)
    return Client(cluster), cluster, n


def run_sweep(config: SweepConfig, out: str | Path, *, samples: Sequence[Sample] | None = None,
              scheduler: str | None = None, workers: int | None = None,
              progress: bool = False, on_row: Callable[[Row], None] | None = None
              ) -> SweepOutcome:
    """Run the samples of ``config`` (default all ``config.runs``; or ``samples``) that have
    no row in ``out/results.jsonl`` yet, on a Dask cluster (``scheduler`` address, else a
    LocalCluster of ``workers`` processes), appending each row as it arrives. Returns the
    rows of all the samples. Raises :class:`SweepError`."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with _exclusive(out):
        return _run_sweep(config, out, samples, scheduler, workers, progress, on_row)


@contextlib.contextmanager
def _exclusive(out: Path) -> Iterator[None]:
    """Hold ``out/sweep.lock`` for the sweep: a second sweep on the same folder (which would
    append the same samples again) is refused while the first runs."""
    try:
        import fcntl
    except ImportError:  # not POSIX: no lock
        yield
        return
    with (out / LOCK).open("a") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise SweepError(f"another sweep is running on {out} (it holds {out / LOCK}); "
                             "wait for it or use another --out") from None
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _run_sweep(config: SweepConfig, out: Path, samples: Sequence[Sample] | None,
               scheduler: str | None, workers: int | None, progress: bool,
               on_row: Callable[[Row], None] | None) -> SweepOutcome:
    from tqdm import tqdm

    samples = list(config.samples() if samples is None else samples)
    results = ResultsFile(out / RESULTS)
    existing = results.read()
    check_resumable(existing, samples, results.path)
    # A run that raised before it had a summary (a missing lookup table, a lost worker) is
    # tried again: its row says nothing about the car.
    pending = [s for s in samples if s.index not in existing or existing[s.index].metrics is None]
    started = datetime.datetime.now().isoformat(timespec="seconds")
    t0 = time.perf_counter()
    _record_session(out / MANIFEST, config, None)  # which sweep the folder holds, from now
    rows = {s.index: existing[s.index] for s in samples
            if s.index in existing and existing[s.index].metrics is not None}
    n_workers, where = 0, scheduler or "LocalCluster"
    if pending:
        from distributed import as_completed

        # The cluster is started whole (a signal meanwhile is raised once it is up), so that
        # the finally below can stop it: no worker is left behind.
        with interrupts.deferred():
            client, cluster, n_workers = _connect(scheduler, workers)
        save_dir = str(out.resolve()) if config.save_runs else None
        bar = tqdm(total=len(samples), initial=len(rows), unit="run", desc=config.name,
                   disable=not progress, smoothing=0.05)
        try:
            futures = client.map(run_sample, pending, save_dir=save_dir, pure=False)
            by_key = {f.key: s for f, s in zip(futures, pending, strict=True)}
            for future in as_completed(futures):
                sample = by_key[future.key]
                if future.status == "error":  # the worker died under it (KilledWorker, ...)
                    exc = future.exception()
                    row = error_row(sample, f"worker error: {type(exc).__name__}: {exc}")
                else:
                    row = future.result()
                future.release()
                with interrupts.deferred():  # the row's line whole
                    results.append(row)
                    rows[row.index] = row
                if on_row is not None:
                    on_row(row)
                bar.update(1)
                ok = sum(r.success for r in rows.values())
                bar.set_postfix_str(f"{ok}/{len(rows)} ok")
        finally:
            # The workers are stopped whatever ends the loop: no signal cuts the shutdown
            # short (one that arrives meanwhile is raised once it is done).
            with interrupts.deferred():
                bar.close()
                client.close()
                if cluster is not None:
                    cluster.close()
    session = Session(started, where, n_workers, len(pending), len(samples) - len(pending),
                      time.perf_counter() - t0)
    _record_session(out / MANIFEST, config, session)
    return SweepOutcome([rows[s.index] for s in samples], session)


def _record_session(path: Path, config: SweepConfig, session: Session | None) -> None:
    """``sweep.json``: the config (as read), versions, and every session's throughput
    (``session`` None: the config alone, written as a session starts)."""
    try:
        manifest = json.loads(path.read_text()) if path.is_file() else {}
    except ValueError:
        manifest = {}
    sessions = list(manifest.get("sessions", [])) if isinstance(manifest, dict) else []
    if session is not None:
        sessions.append(dataclasses.asdict(session)
                        | {"runs_per_minute": session.runs_per_minute})
    manifest = {"config": config.to_dict(), "mjdrift_version": package_version("mjdrift"),
                "dask_version": package_version("dask"), "sessions": sessions}
    atomic_write(path, (json.dumps(json_ready(manifest), indent=2) + "\n").encode())


# Fields of a sweep file that do not change which samples it draws (a folder holding the same
# sweep with other values of these is resumed: --runs extends it, the report is redrawn).
NOT_IDENTITY = ("runs", "source", "goal", "bins", "save_runs")


def sweep_difference(config: SweepConfig, recorded: Any) -> str | None:
    """The first field by which the sweep recorded in a folder (sweep.json's ``config``)
    is another sweep than ``config`` (its samples differ; :data:`NOT_IDENTITY` aside), or
    None for the same sweep. A field the recorded one lacks (an earlier version's) counts
    with its default."""
    if not isinstance(recorded, dict):
        return "config"
    defaults = SweepConfig(name="", source="", runs=1, seed=0, tasks=(), laps=1, start=(),
                           controller="", reference="").to_dict()
    for key, value in config.to_dict().items():
        if key in NOT_IDENTITY:
            continue
        old = recorded.get(key, defaults.get(key))
        if key == "cases":
            try:
                old = [Sample.from_dict(c).to_dict() for c in old or ()]
            except (TypeError, ValueError, KeyError, AttributeError):
                return key
        if _normal(old) != _normal(value):
            return key
    return None


def _normal(value: Any) -> Any:
    return json.loads(json.dumps(json_ready(value)))


# --- statistics -------------------------------------------------------------------------------

def wilson(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (successes out of n); (0, 1) for n = 0.

    centre = (p + z^2 / 2n) / (1 + z^2 / n),
    half width = z / (1 + z^2 / n) * sqrt(p (1 - p) / n + z^2 / 4n^2)."""
    if n <= 0:
        return 0.0, 1.0
    if not 0 <= successes <= n:
        raise ValueError(f"successes must be between 0 and n={n}, got {successes}")
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    # The interval contains p; at 0 or n successes rounding can put a bound a few ulp past it.
    return max(0.0, min(p, centre - half)), min(1.0, max(p, centre + half))


@dataclass(frozen=True)
class BinStat:
    label: str
    runs: int
    successes: int
    low: float  # Wilson 95 % interval
    high: float
    landing_median_m: float | None  # median over the runs of their worst landing |e_pos|
    centre: float | None = None  # the bin's centre (numeric parameters)

    @property
    def rate(self) -> float | None:
        return self.successes / self.runs if self.runs else None


def bin_stat(label: str, rows: Sequence[Row], centre: float | None = None) -> BinStat:
    ok = sum(r.success for r in rows)
    low, high = wilson(ok, len(rows))
    landings = [r.metrics.landing_e_pos_max_m for r in rows
                if r.metrics is not None and r.metrics.landing_e_pos_max_m is not None]
    return BinStat(label, len(rows), ok, low, high,
                   statistics.median(landings) if landings else None, centre)


@dataclass(frozen=True)
class Breakdown:
    """The success rate per bin of one parameter."""

    parameter: str  # the Sample field
    title: str
    bins: tuple[BinStat, ...]


def _edges(low: float, high: float, bins: int) -> list[float]:
    return [low + (high - low) * k / bins for k in range(bins + 1)]


def _numeric_bins(rows: Sequence[Row], value: Callable[[Sample], float], low: float,
                  high: float, bins: int, fmt: str, suffix: str = "") -> list[BinStat]:
    edges = _edges(low, high, bins)
    out = []
    for k in range(bins):
        a, b = edges[k], edges[k + 1]
        last = k == bins - 1
        members = [r for r in rows if a <= value(r.params) < b
                   or (last and value(r.params) == b)]
        label = f"[{a:{fmt}}, {b:{fmt}}{']' if last else ')'}{suffix}"
        out.append(bin_stat(label, members, (a + b) / 2))
    return out


def _categories(rows: Sequence[Row], value: Callable[[Sample], Any],
                order: Iterable[Any] | None = None) -> list[BinStat]:
    values = list(order) if order is not None else sorted({value(r.params) for r in rows},
                                                          key=str)
    return [bin_stat(str(v), [r for r in rows if value(r.params) == v]) for v in values]


def breakdowns(config: SweepConfig, rows: Sequence[Row]) -> list[Breakdown]:
    """The success rate per bin of every parameter the sweep varies (equal-width bins of
    each sampled range, one bin per value otherwise)."""
    out = []
    if config.fixed:
        return [Breakdown("name", "run", tuple(bin_stat(r.name, [r]) for r in rows))]
    if config.grids:  # per cell of each map instead: mjdrift.analysis.envelope
        return []
    bins = config.bins

    def friction_bins(subset: Sequence[Row]) -> list[BinStat]:
        fbins: list[BinStat] = []
        for fr in config.friction:
            in_range = [r for r in subset if r.params.library == fr.library
                        and fr.low <= r.params.friction_scale <= fr.high]
            lib = Path(fr.library).name if Path(fr.library).is_absolute() else fr.library
            if fr.high > fr.low:
                fbins += _numeric_bins(in_range, lambda s: s.friction_scale, fr.low, fr.high,
                                       bins, ".3f", f" ({lib})")
            else:
                fbins.append(bin_stat(f"{fr.low:.3f} ({lib})", in_range, fr.low))
        return fbins

    def delay_bins(subset: Sequence[Row]) -> list[BinStat]:
        return _numeric_bins(subset, lambda s: s.delay_ms, config.delay_ms.low,
                             config.delay_ms.high, bins, ".1f")

    numeric = []
    if sum(f.high > f.low for f in config.friction) or len(config.friction) > 1:
        numeric.append(("friction_scale", "friction scale", friction_bins))
    if config.delay_ms is not None and config.delay_ms.varies:
        numeric.append(("delay_ms", "actuator delay (ms)", delay_bins))
    for key, title, make in numeric:
        out.append(Breakdown(key, title, tuple(make(rows))))
    if 0.0 < config.noise_probability < 1.0:
        # The same bins with the noise apart: what each range does without and with it.
        for key, title, make in numeric:
            for label, flag in (("off", False), ("on", True)):
                subset = [r for r in rows if r.params.noise == flag]
                out.append(Breakdown(f"{key}|noise={label}", f"{title}, pose noise {label}",
                                     tuple(make(subset))))
    if len(config.sensing) > 1:
        out.append(Breakdown("sensing", "sensing profile", tuple(_categories(
            rows, lambda s: s.sensing, dict.fromkeys(n for n, _ in config.sensing)))))
    elif 0.0 < config.noise_probability < 1.0:
        out.append(Breakdown("noise", "pose noise", tuple(
            bin_stat(label, [r for r in rows if r.params.noise == flag])
            for label, flag in (("off", False), ("on", True)))))
    if len(config.start) > 1:
        out.append(Breakdown("start", "start state",
                             tuple(_categories(rows, lambda s: s.start, dict.fromkeys(
                                 config.start)))))
    if len(config.tasks) > 1:
        out.append(Breakdown("task", "task", tuple(_categories(
            rows, lambda s: s.task, dict.fromkeys(config.tasks)))))
    p = config.placement
    if p.rotation_deg.varies:
        out.append(Breakdown("rotation_deg", "placement rotation (deg)", tuple(_numeric_bins(
            rows, lambda s: s.rotation_deg, p.rotation_deg.low, p.rotation_deg.high, bins,
            ".0f"))))
    for axis, rng in ((0, p.translation_x_m), (1, p.translation_y_m)):
        if rng.varies:
            out.append(Breakdown(f"translation_m[{axis}]", f"placement {'xy'[axis]} (m)",
                                 tuple(_numeric_bins(rows, lambda s, a=axis: s.translation_m[a],
                                                     rng.low, rng.high, bins, ".2f"))))
    return out


# --- the report -------------------------------------------------------------------------------

def _pct(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.1f} %"


def _num(value: float | None, fmt: str) -> str:
    return "-" if value is None else format(value, fmt)


def _verdict(stat: BinStat, goal: float) -> str:
    if not stat.runs:
        return "no runs"
    if stat.high < goal:
        return "**SHORT** (the interval is below the goal)"
    if stat.rate < goal:
        return "short"
    return "ok"


def _describe(config: SweepConfig) -> list[str]:
    if config.fixed:
        lines = [f"Fixed runs ([[case]]): {', '.join(c.name for c in config.cases)}."]
        changed = [c for c in config.cases if c.overrides]
        if changed:
            lines.append("Parameter overrides: " + "; ".join(
                f"{c.name}: {c.overrides_text()}" for c in changed) + ".")
        return lines
    tasks = ", ".join(Path(t).name for t in config.tasks)
    variant = "" if config.planner == "tuned" else f", planner {config.planner}"
    lines = [f"Tasks {tasks}, {config.laps} laps, controller {config.controller} "
             f"({config.reference} reference{variant}), start {' / '.join(config.start)}"
             f"{'' if config.max_time_s is None else f', time limit {config.max_time_s} s'}."]
    fr = "; ".join(f"x U[{f.low}, {f.high}] with the {f.library} library"
                   + ("" if len(config.friction) == 1 else f" (weight {f.weight})")
                   for f in config.friction)
    d = config.delay_ms
    lines.append(f"Sampled: friction scale {fr}; actuator delay "
                 + ("params.toml's" if d is None else f"U[{d.low}, {d.high}] ms")
                 + ("; sensing profiles " + ", ".join(f"{n} (weight {w:g})"
                                                      for n, w in config.sensing)
                    if config.sensing else
                    f"; pose noise with probability {config.noise_probability}")
                 + " (seed "
                 + ("drawn per sample" if config.noise_seed is None else str(config.noise_seed))
                 + ")" + ("" if config.placement == type(config.placement)() else
                          f"; placement {config.placement}") + ".")
    for g in config.grids:
        fixed = fixed_text(g)
        lines.append(f"Grid `{g.name}` (its values replace the sampled ones): {g.x} "
                     f"{list(g.x_values)} x {g.y} {list(g.y_values)}, {g.runs} run(s) per "
                     f"cell{f', {fixed}' if fixed else ''}.")
    if config.params:
        lines.append(f"Parameter overrides ([params], every run): "
                     f"{overrides_text(config.params)}.")
    return lines


def _short_bins(parts: Sequence[Breakdown], goal: float) -> list[str]:
    return [f"{b.title} {s.label}: {s.successes}/{s.runs}" for b in parts for s in b.bins
            if s.runs and s.rate < goal and "|" not in b.parameter]


def report_markdown(config: SweepConfig, rows: Sequence[Row],
                    sessions: Sequence[dict] = (), figures: Sequence[str] = ()) -> str:
    """report.md: the success rate and its Wilson interval, overall and per parameter bin,
    the failures, throughput per session and the figures."""
    n, ok = len(rows), sum(r.success for r in rows)
    low, high = wilson(ok, n)
    rate = ok / n if n else None
    met = rate is not None and rate >= config.goal
    lines = [f"# Sweep `{config.name}`: {n} runs", "",
             f"Config `{config.source}`" + ("" if config.fixed else f", seed {config.seed}")
             + ".", *_describe(config), "",
             f"**Success: {ok}/{n} = {_pct(rate)} (Wilson 95 % interval "
             f"{_pct(low)} - {_pct(high)})**; goal {_pct(config.goal)}: "
             + ("met." if met else "NOT met."), "",
             f"Success means: {SUCCESS_RULE}", ""]
    if config.grids:
        lines += markdown(config, rows, FIGURE if FIGURE in figures else None)
        figures = [f for f in figures if f != FIGURE]
    parts = breakdowns(config, rows)
    short = _short_bins(parts, config.goal)
    if short and not config.fixed:
        lines += ["Below the goal in: " + "; ".join(short) + ".", ""]
    if parts:
        lines += ["## Per parameter bin", ""]
    for part in parts:
        lines += [f"### {part.title}", "",
                  "| bin | runs | successes | rate | Wilson 95 % | median worst landing "
                  "\\|e_pos\\| (m) | vs goal |", "|---|---|---|---|---|---|---|"]
        for s in part.bins:
            lines.append(f"| {s.label} | {s.runs} | {s.successes} | {_pct(s.rate)} | "
                         f"{_pct(s.low)} - {_pct(s.high)} | {_num(s.landing_median_m, '.3f')}"
                         f" | {_verdict(s, config.goal)} |")
        lines.append("")
    failed = [r for r in rows if not r.success]
    lines += ["## Failures", ""]
    if failed:
        lines += ["| sample | task | friction | library | delay (ms) | noise (seed) | start | "
                  "placement | why |", "|---|---|---|---|---|---|---|---|---|"]
        for r in failed:
            p = r.params
            lib = Path(p.library).name if Path(p.library).is_absolute() else p.library
            place = "-" if not (p.rotation_deg or any(p.translation_m)) else \
                f"{p.rotation_deg:.0f} deg, ({p.translation_m[0]:.2f}, {p.translation_m[1]:.2f})"
            noise = "off" if not p.noise else f"on ({p.seed})" if p.sensing == "degraded" \
                else f"{p.sensing} ({p.seed})"
            if p.noise and p.noise_scale != 1.0:
                noise += f" x{p.noise_scale:g}"
            lines.append(f"| {r.name} | {Path(p.task).name} | {p.friction_scale:.3f} | {lib} | "
                         f"{_num(p.delay_ms, '.1f')} | {noise} | "
                         f"{p.start} | {place} | {r.reason} |")
    else:
        lines.append("None.")
    lines.append("")
    walls = [r.wall_time_s for r in rows]
    lines += ["## Throughput", ""]
    if walls:
        lines.append(f"Wall time per run: median {statistics.median(walls):.1f} s, "
                     f"max {max(walls):.1f} s (in the worker; a worker's first run also loads its "
                     "library and compiles the kernels).")
    for s in (s for s in sessions if s.get("runs")):  # the sessions that ran something
        rpm = s.get("runs_per_minute")
        lines.append(f"- {s['started']}: {s['runs']} runs ({s['skipped']} already there) on "
                     f"{s['workers']} workers ({s['scheduler']}) in {s['wall_time_s']:.0f} s"
                     + ("" if rpm is None else f": {rpm:.1f} runs/min"))
    lines.append("")
    if figures:
        lines += ["## Figures", ""] + [f"![{Path(f).stem}]({f})" for f in figures] + [""]
    return "\n".join(lines)


def plot_sweep(config: SweepConfig, rows: Sequence[Row], out: Path) -> list[str]:
    """success.png (success rate per bin of friction scale and delay, with Wilson intervals)
    and landing.png (each run's worst landing |e_pos| against friction scale and delay);
    returns the file names written (none when neither parameter varies). A sweep of
    [[grid]] maps draws their heat maps instead (envelope.png,
    :func:`mjdrift.analysis.envelope.plot_envelope`)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if config.grids:  # the heat maps of the cells
        plot_envelope(config, rows, out / FIGURE)
        return [FIGURE]
    parts = {b.parameter: b for b in breakdowns(config, rows)}
    axes_of = [(key, title) for key, title in (("friction_scale", "friction scale"),
                                               ("delay_ms", "actuator delay (ms)"))
               if len({getattr(r.params, key) for r in rows}) > 1]
    if not axes_of:
        return []
    written = []
    fig, axes = plt.subplots(1, len(axes_of), figsize=(5.5 * len(axes_of), 4), squeeze=False)
    for ax, (key, title) in zip(axes[0], axes_of, strict=True):
        part = parts.get(key)
        stats = [s for s in (part.bins if part else ()) if s.runs and s.centre is not None]
        if stats:
            x = [s.centre for s in stats]
            y = [s.rate for s in stats]
            err = [[s.rate - s.low for s in stats], [s.high - s.rate for s in stats]]
            ax.errorbar(x, y, yerr=err, fmt="o-", capsize=4, label="success rate (Wilson 95 %)")
        ax.axhline(config.goal, color="tab:green", ls="--", lw=1, label=f"goal {config.goal}")
        ax.set_xlabel(title)
        ax.set_ylabel("success rate")
        ax.set_ylim(-0.02, 1.05)
        ax.grid(alpha=0.3)
        ax.legend(loc="lower left", fontsize=8)
    fig.suptitle(f"{config.name}: success per bin ({len(rows)} runs)")
    fig.tight_layout()
    fig.savefig(out / "success.png", dpi=110)
    plt.close(fig)
    written.append("success.png")

    fig, axes = plt.subplots(1, len(axes_of), figsize=(5.5 * len(axes_of), 4), squeeze=False)
    for ax, (key, title) in zip(axes[0], axes_of, strict=True):
        for success, style in ((True, dict(c="tab:blue", marker="o", label="success")),
                               (False, dict(c="tab:red", marker="x", label="failure"))):
            pts = [(getattr(r.params, key), r.metrics.landing_e_pos_max_m) for r in rows
                   if r.success == success and r.metrics is not None
                   and r.metrics.landing_e_pos_max_m is not None
                   and getattr(r.params, key) is not None]
            if pts:
                ax.scatter(*zip(*pts, strict=True), s=14, alpha=0.7, **style)
        ax.set_xlabel(title)
        ax.set_ylabel("worst landing |e_pos| at hand-over (m)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"{config.name}: landing error after the inertia drifts")
    fig.tight_layout()
    fig.savefig(out / "landing.png", dpi=110)
    plt.close(fig)
    written.append("landing.png")
    return written


def write_report(config: SweepConfig, rows: Sequence[Row], out: str | Path) -> Path:
    """report.md and its figures in ``out``; returns the report's path."""
    out = Path(out)
    sessions = []
    if (out / MANIFEST).is_file():
        try:
            sessions = json.loads((out / MANIFEST).read_text()).get("sessions", [])
        except ValueError:
            sessions = []
    figures = plot_sweep(config, rows, out)
    text = report_markdown(config, rows, sessions, figures)
    atomic_write(out / REPORT, text.encode())
    return out / REPORT
