"""Figures of an episode: the driven path over the target circles, and the errors over time.

Inputs are a task and an episode log (the columns of :data:`mjdrift.sim.recorder.LOG_COLUMNS`:
world-frame positions in m, errors in m and rad, time in s). Colours follow the paper's
figures: target circles grey, entry thin dark grey, sustained drift blue, inertia drift red.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: no display is needed or wanted
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from mjdrift.analysis.metrics import settled_window  # noqa: E402
from mjdrift.tasks import Task  # noqa: E402

MODE_STYLE = {
    "entry": {"color": "0.25", "lw": 0.8, "label": "entry"},
    "sustained": {"color": "tab:blue", "lw": 1.2, "label": "sustained drift"},
    "inertia": {"color": "tab:red", "lw": 1.4, "label": "inertia drift"},
}


def _runs(mode: np.ndarray) -> list[tuple[str, int, int]]:
    """Maximal runs of equal mode as (mode, first index, last index inclusive)."""
    if mode.size == 0:
        return []
    cuts = np.flatnonzero(mode[1:] != mode[:-1]) + 1
    starts = np.r_[0, cuts]
    ends = np.r_[cuts, mode.size]
    return [(str(mode[a]), int(a), int(b - 1)) for a, b in zip(starts, ends, strict=True)]


def plot_path(task: Task, log: Mapping[str, np.ndarray], path: str | Path,
              title: str | None = None) -> None:
    """path.png: target circles and the CoM path coloured by mode, equal axes (m)."""
    fig, ax = plt.subplots(figsize=(6.0, 6.0))
    theta = np.linspace(0.0, 2.0 * np.pi, 361)
    for circle in {c.center: c for c in task.circles}.values():
        ax.plot(circle.center[0] + task.radius * np.cos(theta),
                circle.center[1] + task.radius * np.sin(theta),
                color="0.7", lw=2.5, zorder=1)
    x, y = np.asarray(log["x"]), np.asarray(log["y"])
    mode = np.asarray(log["mode"])
    labelled = set()
    for m, a, b in _runs(mode):
        style = dict(MODE_STYLE[m])
        label = style.pop("label")
        # Overlap one sample so consecutive segments join without a gap.
        ax.plot(x[a:b + 2], y[a:b + 2], zorder=2, label=None if m in labelled else label,
                **style)
        labelled.add(m)
    ax.plot(*task.start[:2], marker="o", color="0.25", ms=4, ls="none", label="start")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title or task.name)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_errors(log: Mapping[str, np.ndarray], path: str | Path, handover_exclusion: float,
                title: str | None = None) -> None:
    """errors.png: e_pos (m), e_slip and e_dir (rad) over time (s); the settled window
    shaded green, the entry shaded grey, inertia drifts shaded red."""
    t = np.asarray(log["t"], dtype=float)
    mode = np.asarray(log["mode"])
    mask, window = settled_window(t, mode, handover_exclusion)
    rows = (("e_pos", "e_pos [m]"), ("e_slip", "e_slip [rad]"), ("e_dir", "e_dir [rad]"))
    fig, axes = plt.subplots(3, 1, figsize=(9.0, 7.0), sharex=True)
    for ax, (name, label) in zip(axes, rows, strict=True):
        values = np.asarray(log[name], dtype=float)
        for m, a, b in _runs(mode):
            if m == "entry":
                ax.axvspan(t[a], t[b], color="0.85", lw=0)
            elif m == "inertia":
                ax.axvspan(t[a], t[b], color="tab:red", alpha=0.12, lw=0)
        for on, a, b in _runs(mask.astype(int).astype(str)):
            if on == "1":
                ax.axvspan(t[a], t[b], color="tab:green", alpha=0.10, lw=0)
        ax.plot(t, values, color="tab:blue", lw=0.8)
        ax.axhline(0.0, color="0.5", lw=0.5)
        if mask.any():
            # Zoom on the settled part: the entry transient would flatten it to a line.
            peak = float(np.max(np.abs(values[mask])))
            ax.set_ylim(-3.0 * peak - 1e-3, 3.0 * peak + 1e-3)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    start = window["start_s"]
    if start is not None:
        for ax in axes:
            ax.axvline(start, color="k", lw=0.8, ls="--")
        axes[0].annotate("entry settled", (start, 1.0), xycoords=("data", "axes fraction"),
                         xytext=(3, -10), textcoords="offset points", fontsize=8)
    axes[-1].set_xlabel("t [s]")
    axes[0].set_title(title or "errors against the targeted circle (green: settled window, "
                      "grey: entry, red: inertia drift)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_inertia(log: Mapping[str, np.ndarray], transitions: list[dict], references: list,
                 path: str | Path, index: int = 0) -> None:
    """Reference (averaged primitive) vs actual reduced state (r, beta, V) and inputs during
    inertia drift ``index`` (the paper's Fig. 7d)."""
    if not transitions or index >= len(transitions) or index >= len(references):
        return
    tr, ref = transitions[index], references[index]
    t = np.asarray(log["t"], dtype=float)
    t0 = tr["t_switch"]
    t1 = tr.get("t_handover", t0 + ref.duration)
    sel = (t >= t0 - 0.3) & (t <= t1 + 0.5)
    tau_t = t0 + np.arange(ref.T) * ref.dt
    fig, axes = plt.subplots(5, 1, figsize=(8, 10), sharex=True)
    rows = (("r", "r [rad/s]", 0), ("beta", "beta [rad]", 1), ("V", "V [m/s]", 2),
            ("omega", "omega [rad/s]", 3), ("delta", "delta [rad]", 4))
    for ax, (key, label, j) in zip(axes, rows, strict=True):
        ax.plot(tau_t, ref.tau[:, j], color="0.5", ls="--", label="reference (averaged primitive)")
        ax.plot(t[sel], np.asarray(log[key], dtype=float)[sel], color="C3",
                label="actual (MuJoCo)" if j < 3 else "command")
        ax.axvspan(t0, t1, color="C3", alpha=0.06)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    axes[-1].set_xlabel("t [s]")
    fig.suptitle(f"inertia drift {index + 1}: circle {tr['from']} -> {tr['to']} "
                 f"({tr['direction']}), predicted error {tr['predicted_error']:.2f}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
