"""The paper's planner and ours: which additions to the paper's state machine are on.

The paper's Fig. 4 machine switches from sustained drift when the errors are within eps_init
and the predicted terminal error within eps_end, tracks the averaged primitive with the
calibration's law, and hands over once |e_slip| <= eps_slip. The project's planner
(:mod:`mjdrift.control.planner`) adds rules on top; ``config/planner_variants.toml`` lists each one
with the ``params.toml [planner]`` values that switch it off. A variant is a parameter
overlay (``{"planner": {key: value}}``) that :func:`mjdrift.params.load_params` applies:

- ``"tuned"``: params.toml as it is (every addition on), minus ``without``;
- ``"paper"``: every addition off, plus ``with_`` (those kept on).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from mjdrift.params import CONFIG_DIR, ParameterError, PlannerParams, read_toml

VARIANTS_FILE = CONFIG_DIR / "planner_variants.toml"
PLANNERS = ("tuned", "paper")
_SCHEMA_VERSION = 1


@dataclass(frozen=True)
class Addition:
    """One addition: its ``name``, what it does, and the [planner] values of its absence."""

    name: str
    description: str
    off: dict[str, Any]


def load_additions(path: str | Path | None = None) -> tuple[Addition, ...]:
    """The additions of ``planner_variants.toml`` (validated: known [planner] keys, a boolean
    for a switch and a number otherwise)."""
    path = Path(path) if path is not None else VARIANTS_FILE
    data = read_toml(path)
    if data.pop("schema_version", None) != _SCHEMA_VERSION:
        raise ParameterError(f"{path}: schema_version must be {_SCHEMA_VERSION}")
    kinds = {f.name: f.type for f in fields(PlannerParams)}
    out = []
    for name, table in data.items():
        where = f"{path} [{name}]"
        if not isinstance(table, dict) or set(table) != {"description", "off"} \
                or not isinstance(table["off"], dict) or not table["off"]:
            raise ParameterError(f"{where}: needs exactly a description and an off table")
        for key, value in table["off"].items():
            if key not in kinds:
                raise ParameterError(f"{where}.off.{key}: not a [planner] key of params.toml")
            switch = kinds[key] in ("bool", bool)
            if switch != isinstance(value, bool) or not isinstance(value, int | float):
                raise ParameterError(f"{where}.off.{key}: expected "
                                     f"{'true or false' if switch else 'a number'}, "
                                     f"got {value!r}")
        out.append(Addition(name, str(table["description"]), dict(table["off"])))
    return tuple(out)


def planner_overlay(planner: str = "tuned", *, without: Iterable[str] = (),
                    with_: Iterable[str] = (),
                    additions: tuple[Addition, ...] | None = None) -> dict[str, dict[str, Any]]:
    """The params overlay of a planner variant (module doc); ValueError naming an unknown
    planner or addition, or a ``without`` on "paper" / ``with_`` on "tuned"."""
    additions = additions if additions is not None else load_additions()
    names = [a.name for a in additions]
    without, with_ = list(without), list(with_)
    if planner not in PLANNERS:
        raise ValueError(f"unknown planner {planner!r} (known: {', '.join(PLANNERS)})")
    unknown = sorted(set(without + with_) - set(names))
    if unknown:
        raise ValueError(f"unknown planner addition(s) {', '.join(unknown)} "
                         f"(known: {', '.join(names)})")
    if (planner == "tuned" and with_) or (planner == "paper" and without):
        raise ValueError("'tuned' has every addition on (switch some off with without=); "
                         "'paper' has every one off (switch some on with with_=)")
    off = set(without) if planner == "tuned" else set(names) - set(with_)
    values: dict[str, Any] = {}
    for addition in additions:
        if addition.name in off:
            values.update(addition.off)
    return {"planner": values} if values else {}


def variant_overlay(spec: str, additions: tuple[Addition, ...] | None = None
                    ) -> dict[str, dict[str, Any]]:  # fmt: skip
    """The overlay of a variant named by one string: ``"tuned"``, ``"paper"``,
    ``"tuned-approach"`` (that addition off), ``"paper+approach+dwell"`` (those on)."""
    planner, *rest = spec.replace("+", " +").replace("-", " -").split()
    if planner == "tuned" and all(r.startswith("-") for r in rest):
        return planner_overlay("tuned", without=[r[1:] for r in rest], additions=additions)
    if planner == "paper" and all(r.startswith("+") for r in rest):
        return planner_overlay("paper", with_=[r[1:] for r in rest], additions=additions)
    raise ValueError(f"planner variant {spec!r}: expected 'tuned' or 'paper', then "
                     "'-NAME' after tuned (an addition off) or '+NAME' after paper (one on)")
