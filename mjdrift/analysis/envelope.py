"""The robustness envelope: the success rate per cell of a sweep's ``[[grid]]`` maps
(:class:`mjdrift.analysis.sweep_config.Grid`), as tables in report.md and as heat maps
(``envelope.png``: one panel per map, each cell coloured by its success rate and annotated
with successes / runs).

A row belongs to the cell of its grid (``Sample.grid``) whose axis values it holds; success
is the sweep's own (:func:`mjdrift.analysis.sweep.judge`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from mjdrift.analysis.sweep_config import Grid, SweepConfig

FIGURE = "envelope.png"
AXIS_TITLES = {"delay_ms": "actuator delay (ms)",
               "noise_scale": "pose noise (x the {profile} profile's std)",
               "friction_scale": "friction scale (x params.toml's tyre friction)"}
AXIS_SHORT = {"delay_ms": "delay", "noise_scale": "noise", "friction_scale": "friction"}


@dataclass(frozen=True)
class Cell:
    x: float
    y: float
    runs: int
    successes: int

    @property
    def rate(self) -> float | None:
        return self.successes / self.runs if self.runs else None


@dataclass(frozen=True)
class GridMap:
    """The cells of one grid, ``cells[j][i]`` at (x_values[i], y_values[j])."""

    grid: Grid
    cells: tuple[tuple[Cell, ...], ...]

    @property
    def runs(self) -> int:
        return sum(c.runs for row in self.cells for c in row)

    @property
    def successes(self) -> int:
        return sum(c.successes for row in self.cells for c in row)


def _same(a: float | None, b: float) -> bool:
    return a is not None and math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-9)


def grid_maps(config: SweepConfig, rows: Sequence) -> list[GridMap]:
    """The success per cell of every grid of ``config`` over ``rows`` (sweep Rows)."""
    out = []
    for g in config.grids:
        mine = [r for r in rows if r.params.grid == g.name]
        cells = []
        for yv in g.y_values:
            line = []
            for xv in g.x_values:
                members = [r for r in mine if _same(getattr(r.params, g.x), xv)
                           and _same(getattr(r.params, g.y), yv)]
                line.append(Cell(xv, yv, len(members), sum(r.success for r in members)))
            cells.append(tuple(line))
        out.append(GridMap(g, tuple(cells)))
    return out


def _profile(config: SweepConfig, grid: Grid) -> str:
    if grid.value("sensing") is not None:
        return str(grid.value("sensing"))
    if config.sensing:
        return "/".join(n for n, _ in config.sensing)
    return "degraded"


def axis_title(config: SweepConfig, grid: Grid, key: str) -> str:
    """The axis label of ``key``; the noise scale's names its profile and the std at x1."""
    name = _profile(config, grid)
    title = AXIS_TITLES[key].format(profile=name)
    if key == "noise_scale" and "/" not in name:
        from mjdrift.sensing import SensingError, profile

        try:
            p = profile(name)
        except SensingError:
            return title
        title = title[:-1] + (f": {1000 * p.pos_noise_std:g} mm, "
                              f"{p.yaw_noise_std:g} rad)")
    return title


def _fmt(key: str, value: float) -> str:
    return f"{value:.2f}" if key == "friction_scale" else f"{value:g}"


def fixed_text(grid: Grid) -> str:
    """``sensing ideal, noise x0`` (empty when the grid fixes nothing)."""
    return ", ".join(f"{AXIS_SHORT.get(k, k)} {v if k == 'sensing' else _fmt(k, v)}"
                     for k, v in grid.fixed)


def _spans(key: str, values: Sequence[float], held: Sequence[bool]) -> str:
    """The runs of consecutive held grid values, ``0.94-1.00, 1.06`` (``none``)."""
    spans, first = [], None
    for i, ok in enumerate([*held, False]):
        if ok and first is None:
            first = i
        elif not ok and first is not None:
            a, b = _fmt(key, values[first]), _fmt(key, values[i - 1])
            spans.append(a if first == i - 1 else f"{a}-{b}")
            first = None
    return ", ".join(spans) or "none"


def held_text(gmap: GridMap, goal: float) -> str:
    """Where the map meets ``goal``: the count of such cells and, per y value, the spans of x
    values whose cells do, e.g. ``12 of 35 cells; noise 0: delay 0-20, 40; noise 2: none``
    (with none, the best cell)."""
    g = gmap.grid
    held = [[c.runs > 0 and c.rate >= goal for c in line] for line in gmap.cells]
    filled = sum(c.runs > 0 for line in gmap.cells for c in line)
    count = sum(map(sum, held))
    if not count:  # none: the best cell instead
        run = [c for line in gmap.cells for c in line if c.runs]
        if not run:
            return f"0 of {filled} cells"
        best = max(run, key=lambda c: c.rate)
        return (f"0 of {filled} cells (the best: {best.successes}/{best.runs} at "
                f"{AXIS_SHORT[g.x]} {_fmt(g.x, best.x)}, {AXIS_SHORT[g.y]} {_fmt(g.y, best.y)})")
    parts = [f"{AXIS_SHORT[g.y]} {_fmt(g.y, line[0].y)}: {AXIS_SHORT[g.x]} "
             f"{_spans(g.x, g.x_values, ok)}" for line, ok in zip(gmap.cells, held, strict=True)]
    return f"{count} of {filled} cells; " + "; ".join(parts)


def markdown(config: SweepConfig, rows: Sequence, figure: str | None = FIGURE) -> list[str]:
    """report.md's "Envelope" section: one k/n table per grid (y down, x across) and where
    each meets the goal."""
    lines = ["## Envelope", ""]
    if figure:
        lines += [f"![envelope]({figure})", ""]
    for gmap in grid_maps(config, rows):
        g = gmap.grid
        fixed = fixed_text(g)
        lines += [f"### {g.name}: {axis_title(config, g, g.x)} (across) by "
                  f"{axis_title(config, g, g.y)} (down)",
                  "", f"{g.runs} run(s) per cell{f', {fixed}' if fixed else ''}; "
                  f"{gmap.successes}/{gmap.runs} successes. Cells: successes/runs.", "",
                  f"| {AXIS_SHORT[g.y]} \\ {AXIS_SHORT[g.x]} | "
                  + " | ".join(_fmt(g.x, v) for v in g.x_values) + " |",
                  "|---" * (len(g.x_values) + 1) + "|"]
        for line in gmap.cells:
            lines.append(f"| {_fmt(g.y, line[0].y)} | " + " | ".join(
                f"{c.successes}/{c.runs}" if c.runs else "-" for c in line) + " |")
        lines += ["", f"At the goal ({100 * config.goal:.0f} %): "
                      f"{held_text(gmap, config.goal)}.", ""]
    return lines


def plot_envelope(config: SweepConfig, rows: Sequence, path: str | Path) -> Path:
    """The heat maps (one panel per grid) of the success rate per cell, each annotated with
    successes/runs (cells without runs grey); returns ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    maps = grid_maps(config, rows)
    widths = [max(len(m.grid.x_values), 3) * 0.75 + 2.0 for m in maps]
    fig, axes = plt.subplots(1, len(maps), figsize=(sum(widths), 4.6), squeeze=False,
                             gridspec_kw={"width_ratios": widths})
    cmap = matplotlib.colormaps["RdYlGn"].with_extremes(bad="0.85")
    image = None
    for ax, gmap in zip(axes[0], maps, strict=True):
        g = gmap.grid
        rate = np.array([[np.nan if c.rate is None else c.rate for c in line]
                         for line in gmap.cells])
        image = ax.imshow(np.ma.masked_invalid(rate), cmap=cmap, vmin=0.0, vmax=1.0,
                          origin="lower", aspect="auto")
        for j, line in enumerate(gmap.cells):
            for i, c in enumerate(line):
                ax.text(i, j, f"{c.successes}/{c.runs}" if c.runs else "-", ha="center",
                        va="center", fontsize=8,
                        color="white" if c.rate is not None and c.rate < 0.25 else "black")
        ax.set_xticks(range(len(g.x_values)), [_fmt(g.x, v) for v in g.x_values],
                      fontsize=8)
        ax.set_yticks(range(len(g.y_values)), [_fmt(g.y, v) for v in g.y_values],
                      fontsize=8)
        ax.set_xlabel(axis_title(config, g, g.x))
        ax.set_ylabel(axis_title(config, g, g.y))
        fixed = fixed_text(g)
        ax.set_title(f"{g.name}: {gmap.successes}/{gmap.runs} ({g.runs}/cell"
                     f"{f', {fixed}' if fixed else ''})", fontsize=9)
    if image is not None:
        fig.colorbar(image, ax=list(axes[0]), shrink=0.85, label="success rate")
    tasks = ", ".join(Path(t).stem for t in config.tasks)
    fig.suptitle(f"{config.name}: success per cell ({config.controller}, {config.reference}; "
                 f"{tasks} {config.laps} laps from {'/'.join(config.start)}; "
                 f"{len(rows)} runs)", fontsize=10)
    path = Path(path)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path
