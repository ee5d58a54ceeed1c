"""Parameters: the one source of truth, read from TOML files in ``mjdrift/config``.

``params.toml`` holds the hand-set platform values (physics step, tyre friction, actuator
lags/delays/limits, estimation noise, controller gains); ``bicycle.toml`` holds the bicycle
design model, written by ``scripts/identify.py``. Every file is validated on load: a missing
file (or one the OS refuses, or not UTF-8 TOML), a missing key, a wrong type or an
out-of-range value raises :class:`ParameterError` naming the file, the key and what to do.
Every number also has a plausible upper bound (``LIMITS`` of its section: far beyond any
1/10-scale car, below what would overflow the simulation or the controllers).

``load_params(overlay=...)`` merges an overlay ``{section: {key: value}}`` onto the file's data
before validation (built from ``--params FILE`` / ``--set section.key=value`` by
:mod:`mjdrift.cli.overrides`): an unknown section or key is an error, the values are checked
exactly like the file's, and :attr:`Params.overrides` records what was overridden.
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, ClassVar, TypeVar

CONFIG_DIR = Path(__file__).resolve().parent / "config"
PARAMS_FILE = CONFIG_DIR / "params.toml"
BICYCLE_FILE = CONFIG_DIR / "bicycle.toml"
SCHEMA_VERSION = 1


class ParameterError(ValueError):
    """A parameter file is missing, malformed or holds an invalid value."""


@dataclass(frozen=True)
class SimParams:
    # |value| <= these (a plausible bound, checked by build_section)
    LIMITS: ClassVar[dict[str, float]] = {"physics_dt": 0.01, "control_dt": 0.1, "gravity": 100.0}

    physics_dt: float  # s
    control_dt: float  # s
    gravity: float  # m/s^2

    def validate(self, where: str) -> None:
        _positive(self, where, "physics_dt", "control_dt", "gravity")
        ratio = self.control_dt / self.physics_dt
        if abs(ratio - round(ratio)) > 1e-6:
            raise ParameterError(
                f"{where}: control_dt ({self.control_dt}) must be a whole multiple of "
                f"physics_dt ({self.physics_dt})"
            )

    @property
    def substeps(self) -> int:
        """Physics steps per control period."""
        return int(round(self.control_dt / self.physics_dt))


@dataclass(frozen=True)
class TyreParams:
    # |value| <= these (a plausible bound, checked by build_section)
    LIMITS: ClassVar[dict[str, float]] = {"friction": 5.0}

    friction: float  # Coulomb sliding friction coefficient of the wheel contacts

    def validate(self, where: str) -> None:
        _positive(self, where, "friction")


@dataclass(frozen=True)
class SteeringParams:
    # |value| <= these (a plausible bound, checked by build_section)
    LIMITS: ClassVar[dict[str, float]] = {"max_angle": 1.2, "time_constant": 1.0,
                                          "delay": 0.5, "kp": 1e4, "kv": 1e3}

    max_angle: float  # rad
    time_constant: float  # s
    delay: float  # s
    kp: float  # N m / rad
    kv: float  # N m s / rad

    def validate(self, where: str) -> None:
        _positive(self, where, "max_angle", "kp")
        _non_negative(self, where, "time_constant", "delay", "kv")


@dataclass(frozen=True)
class DriveParams:
    # |value| <= these (a plausible bound, checked by build_section)
    LIMITS: ClassVar[dict[str, float]] = {"omega_max": 2000.0, "time_constant": 1.0,
                                          "delay": 0.5, "kv": 1e3, "max_torque": 100.0}

    omega_max: float  # rad/s
    time_constant: float  # s
    delay: float  # s
    kv: float  # N m s / rad
    max_torque: float  # N m

    def validate(self, where: str) -> None:
        _positive(self, where, "omega_max", "kv", "max_torque")
        _non_negative(self, where, "time_constant", "delay")


@dataclass(frozen=True)
class EstimationParams:
    # |value| <= these (a plausible bound, checked by build_section)
    LIMITS: ClassVar[dict[str, float]] = {
        "accel_psd": 1e4, "yaw_accel_psd": 1e5, "model_accel_psd": 1e4,
        "model_yaw_accel_psd": 1e5, "gyro_std": 10.0, "accel_std": 100.0,
        "model_bias_psd": 1e4, "model_yaw_bias_psd": 1e5, "initial_bias_std": 100.0,
        "initial_yaw_bias_std": 1000.0}

    model_based: bool  # the design-model EKF (mjdrift.control.estimator); else the pose filter
    latency_compensation: bool  # model EKF: a frame fused at its capture time
    model_accel_psd: float  # (m/s^2)^2 s, model EKF: white acceleration per world axis
    model_yaw_accel_psd: float  # (rad/s^2)^2 s, model EKF: white yaw acceleration
    model_bias_psd: float  # (m/s^2)^2 / s, model EKF: random walk of the acceleration bias
    model_yaw_bias_psd: float  # (rad/s^2)^2 / s, model EKF: random walk of the yaw bias
    initial_bias_std: float  # m/s^2, model EKF: acceleration bias std at the start
    initial_yaw_bias_std: float  # rad/s^2, model EKF: yaw-acceleration bias std at the start
    gyro_std: float  # rad/s, model EKF: gyro z against the world yaw rate
    fuse_accel: bool  # model EKF: fuse the accelerometer's body x, y
    accel_std: float  # m/s^2, model EKF: accelerometer against the model's acceleration
    accel_psd: float  # (m/s^2)^2 s, pose filter
    yaw_accel_psd: float  # (rad/s^2)^2 s, pose filter
    turn_coupling: float  # pose filter: velocity turns at this times the yaw rate (0: CV)

    def validate(self, where: str) -> None:
        if not 0.0 <= self.turn_coupling <= 1.0:
            raise ParameterError(f"{where}.turn_coupling: must be in [0, 1], got "
                                 f"{self.turn_coupling}")
        _positive(self, where, "accel_psd", "yaw_accel_psd", "model_accel_psd",
                  "model_yaw_accel_psd", "gyro_std", "accel_std", "model_bias_psd",
                  "model_yaw_bias_psd", "initial_bias_std", "initial_yaw_bias_std")


@dataclass(frozen=True)
class CheckParams:
    # |value| <= these (a plausible bound, checked by build_section)
    LIMITS: ClassVar[dict[str, float]] = {"max_speed": 1000.0, "max_tilt": math.pi}

    max_speed: float  # m/s
    max_tilt: float  # rad

    def validate(self, where: str) -> None:
        _positive(self, where, "max_speed", "max_tilt")


@dataclass(frozen=True)
class SustainedParams:
    """Gains of the sustained-drift controller (see params.toml [sustained] for units)."""

    # |value| <= these (a plausible bound, checked by build_section)
    LIMITS: ClassVar[dict[str, float]] = {
        "steer_ff": 1.0, "beta_kp": 100.0, "beta_ki": 100.0, "beta_int_limit": math.pi / 2,
        "yaw_kr": 100.0, "pos_kp": 100.0, "dir_kd": 100.0, "curvature_min": 100.0,
        "curvature_max": 100.0, "alat_init": 100.0, "alat_tau": 100.0, "speed_kp": 1e4,
        "speed_ki": 1e4, "speed_int_limit": 2000.0, "beta_omega_k": 1e4, "lock_omega_k": 1e4,
        "slip_ratio": 20.0, "slip_ratio_slope": 20.0}

    steer_ff: float
    beta_kp: float
    beta_ki: float
    beta_int_limit: float
    yaw_kr: float
    pos_kp: float
    dir_kd: float
    curvature_min: float
    curvature_max: float
    alat_init: float
    alat_tau: float
    speed_kp: float
    speed_ki: float
    speed_int_limit: float
    beta_omega_k: float
    lock_omega_k: float
    slip_ratio: float
    slip_ratio_slope: float

    def validate(self, where: str) -> None:
        _positive(self, where, "curvature_min", "curvature_max", "alat_init", "alat_tau",
                  "slip_ratio")
        _non_negative(self, where, "beta_kp", "beta_ki", "beta_int_limit", "yaw_kr", "pos_kp",
                      "dir_kd", "speed_kp", "speed_ki", "speed_int_limit", "beta_omega_k",
                      "lock_omega_k")
        if self.curvature_min >= self.curvature_max:
            raise ParameterError(f"{where}: curvature_min must be below curvature_max")


@dataclass(frozen=True)
class EntryParams:
    """Guide manoeuvre from rest into sustained drift (params.toml [entry])."""

    # |value| <= these (a plausible bound, checked by build_section)
    LIMITS: ClassVar[dict[str, float]] = {
        "speed": 10.0, "accel": 50.0, "heading_kp": 100.0, "lateral_kp": 100.0,
        "kick_lead": 10.0, "kick_steer": math.pi / 2, "kick_omega": 2000.0,
        "handover_beta": math.pi / 2, "timeout": 600.0}

    speed: float
    accel: float
    heading_kp: float
    lateral_kp: float
    kick_lead: float
    kick_steer: float
    kick_omega: float
    handover_beta: float
    timeout: float

    def validate(self, where: str) -> None:
        _positive(self, where, "speed", "accel", "kick_steer", "kick_omega", "handover_beta",
                  "timeout")
        _non_negative(self, where, "heading_kp", "lateral_kp", "kick_lead")


@dataclass(frozen=True)
class SettleParams:
    """When a sustained drift counts as settled (params.toml [settle])."""

    # |value| <= these (a plausible bound, checked by build_section)
    LIMITS: ClassVar[dict[str, float]] = {"e_pos": 10.0, "e_slip": math.pi, "e_dir": math.pi,
                                          "hold": 600.0}

    e_pos: float  # m
    e_slip: float  # rad
    e_dir: float  # rad
    hold: float  # s

    def validate(self, where: str) -> None:
        _positive(self, where, "e_pos", "e_slip", "e_dir")
        _non_negative(self, where, "hold")


@dataclass(frozen=True)
class PlannerParams:
    """Thresholds of the primitive-based planner (params.toml [planner])."""

    # |value| <= these (a plausible bound, checked by build_section)
    LIMITS: ClassVar[dict[str, float]] = {
        "dwell": 100.0, "init_e_pos": 10.0, "init_e_slip": math.pi, "init_e_dir": math.pi,
        "end_error": 1e3, "state_filter": 10.0, "scale_e_pos": 10.0, "scale_e_slip": math.pi,
        "scale_e_dir": math.pi, "handover_e_slip": math.pi, "settle_timeout": 600.0,
        "handover_min_fraction": 1.0, "fallback_margin": 10.0, "approach_offset": math.pi / 2,
        "approach_time": 60.0, "approach_patience": 60.0, "approach_gain": 10.0,
        "approach_max": math.pi / 2, "tracking_yaw_gain": 100.0, "tracking_rate_scale": 10.0,
        "tracking_speed_scale": 100.0, "tracking_error_filter": 10.0, "landing_bias_gain": 1.0,
        "landing_bias_max": 10.0, "landing_bias_max_dir": math.pi}

    dwell: float  # revolutions
    init_e_pos: float  # m
    init_e_slip: float  # rad
    init_e_dir: float  # rad
    end_error: float  # scaled
    state_filter: float  # s
    scale_e_pos: float  # m
    scale_e_slip: float  # rad
    scale_e_dir: float  # rad
    handover_e_slip: float  # rad
    settle_timeout: float  # s
    handover_min_fraction: float
    fallback_margin: float  # relative
    approach_offset: float  # rad, initial sideslip offset of the approach
    approach_time: float  # s
    approach_patience: float  # s
    approach_gain: float  # rad per m of landing error
    approach_max: float  # rad
    tracking_yaw_gain: float  # rad of steering per rad of yaw lag behind the primitive
    tracking_rate_scale: float  # fraction of calibration.toml k_r the planner's tracker uses
    tracking_speed_scale: float  # multiple of calibration.toml k_V the planner's tracker uses
    tracking_error_filter: float  # s, time constant of the low-pass on its tracking errors
    landing_bias_gain: float  # fraction of each landing's miss learned into the prediction
    landing_bias_max: float  # m, |learned landing bias| limit
    landing_bias_max_dir: float  # rad, |learned e_dir bias| limit
    # Switches of the additions to the paper's state machine (mjdrift.control.planner_variants).
    wait_for_settled: bool  # leave a circle only once the last hand-over's drift has settled
    switch_at_minimum: bool  # switch at the first local minimum of e_hat below eps_end
    fallback: bool  # after a revolution with no e_hat below eps_end, lower the bar
    grip_similarity: bool  # use the library through the car's estimated grip ([grip])

    def validate(self, where: str) -> None:
        _positive(self, where, "init_e_pos", "init_e_slip", "init_e_dir", "end_error",
                  "scale_e_pos", "scale_e_slip", "scale_e_dir", "handover_e_slip",
                  "settle_timeout")
        _non_negative(self, where, "dwell", "handover_min_fraction", "state_filter",
                      "fallback_margin", "approach_time", "approach_patience", "approach_gain",
                      "approach_max", "tracking_yaw_gain", "tracking_rate_scale",
                      "tracking_speed_scale", "tracking_error_filter", "landing_bias_gain",
                      "landing_bias_max", "landing_bias_max_dir")
        if abs(self.approach_offset) > self.approach_max:
            raise ParameterError(f"{where}.approach_offset: |{self.approach_offset}| exceeds "
                                 f"approach_max {self.approach_max}")
        if self.handover_min_fraction > 1:
            raise ParameterError(f"{where}.handover_min_fraction: must be in [0, 1]")


@dataclass(frozen=True)
class GripParams:
    """The estimate of the car's grip relative to the library's design (params.toml [grip],
    :mod:`mjdrift.control.grip`), used by ``[planner] grip_similarity`` and ``--adapt``."""

    # |value| <= these (a plausible bound, checked by build_section)
    LIMITS: ClassVar[dict[str, float]] = {"time_constant": 600.0, "settle_time": 600.0,
                                          "min_ratio": 1.0, "max_ratio": 10.0}

    time_constant: float  # s, low-pass of the sustained drift's lateral acceleration
    settle_time: float  # s after the entry or a hand-over whose samples do not count
    min_ratio: float  # the ratio is clipped to [min_ratio, max_ratio]
    max_ratio: float

    def validate(self, where: str) -> None:
        if not self.time_constant > 0 or not self.settle_time >= 0:
            raise ParameterError(f"{where}: time_constant must be > 0 s and settle_time >= 0 s")
        if not 0 < self.min_ratio <= 1 <= self.max_ratio:
            raise ParameterError(f"{where}: need 0 < min_ratio <= 1 <= max_ratio, got "
                                 f"{self.min_ratio}, {self.max_ratio}")


@dataclass(frozen=True)
class DelayCompensationParams:
    """Prediction of the state over the actuators' transport delay (params.toml
    [delay_compensation], :mod:`mjdrift.control.delay`)."""

    # |value| <= these (a plausible bound, checked by build_section)
    LIMITS: ClassVar[dict[str, float]] = {"tuned_delay": 0.5}

    enabled: bool  # the drivers see the state predicted over the delay
    tuned_delay: float  # s, the delay the controllers and the library were tuned with
    bicycle: bool  # predict with the bicycle design model and the commands sent (else kinematic)

    def validate(self, where: str) -> None:
        _non_negative(self, where, "tuned_delay")


@dataclass(frozen=True)
class Params:
    """All platform parameters (``params.toml``).

    ``overrides`` records the overlay applied on load (:func:`load_params`): sorted
    ``(section, key, value)`` triples with the values as validated, ``()`` for none.
    """

    sim: SimParams
    tyre: TyreParams
    steering: SteeringParams
    drive: DriveParams
    estimation: EstimationParams
    checks: CheckParams
    sustained: SustainedParams
    entry: EntryParams
    settle: SettleParams
    planner: PlannerParams
    grip: GripParams
    delay_compensation: DelayCompensationParams
    source: str = "<memory>"
    overrides: tuple[tuple[str, str, Any], ...] = ()

    def replace(self, **sections: Any) -> Params:
        """A copy with whole sections replaced, e.g. ``p.replace(tyre=TyreParams(0.3))``
        (``overrides`` is kept as it is: it records the load, not later replacements)."""
        return dataclasses.replace(self, **sections)

    @property
    def overrides_dict(self) -> dict[str, Any]:
        """The overrides, JSON-ready: ``{"planner.dwell": 0.5}`` (``{}`` for none)."""
        return {f"{section}.{key}": value for section, key, value in self.overrides}


_SECTIONS = {
    "sim": SimParams,
    "tyre": TyreParams,
    "steering": SteeringParams,
    "drive": DriveParams,
    "estimation": EstimationParams,
    "checks": CheckParams,
    "sustained": SustainedParams,
    "entry": EntryParams,
    "settle": SettleParams,
    "planner": PlannerParams,
    "grip": GripParams,
    "delay_compensation": DelayCompensationParams,
}

T = TypeVar("T")


def read_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file, turning every failure into a :class:`ParameterError`."""
    path = Path(path)
    if os.path.lexists(path) and not path.exists():
        raise ParameterError(f"{path}: cannot read (a broken symbolic link or a symlink loop)")
    if path.is_dir():
        raise ParameterError(f"{path}: is a directory, not a parameter file")
    if not path.exists():
        raise ParameterError(f"parameter file not found: {path}")
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ParameterError(f"{path}: not valid TOML ({exc}); fix the syntax") from None
    except RecursionError:
        raise ParameterError(f"{path}: nested too deeply to be a parameter file") from None
    except UnicodeDecodeError as exc:
        raise ParameterError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start}); "
                             "save it as UTF-8 TOML") from None
    except OSError as exc:
        raise ParameterError(f"{path}: cannot read ({exc.strerror or exc})") from None


def build_section(cls: type[T], table: Any, where: str) -> T:
    """Build dataclass ``cls`` from a TOML table, checking keys and types: a number for every
    field but those annotated ``bool``, which take a TOML boolean; a field whose default is
    None may be left out."""
    if not isinstance(table, dict):
        raise ParameterError(f"{where}: expected a table, got {type(table).__name__}")
    names = [f.name for f in fields(cls) if f.name != "source"]
    optional = {f.name for f in fields(cls) if f.default is None}  # None: left out = unset
    missing = [n for n in names if n not in table and n not in optional]
    if missing:
        raise ParameterError(f"{where}: missing key(s) {', '.join(missing)}")
    unknown = sorted(set(table) - set(names))
    if unknown:
        raise ParameterError(
            f"{where}: unknown key(s) {', '.join(unknown)} (known: {', '.join(names)})"
        )
    values: dict[str, Any] = {}
    switches = {f.name for f in fields(cls) if f.type in ("bool", bool)}
    for name in names:
        if name not in table:
            continue  # an optional field: its default
        value = table[name]
        if name in switches:
            if not isinstance(value, bool):
                raise ParameterError(f"{where}.{name}: expected true or false, got {value!r}")
            values[name] = value
            continue
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ParameterError(f"{where}.{name}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ParameterError(f"{where}.{name}: must be finite, got {value!r}")
        values[name] = float(value)
    for name, limit in getattr(cls, "LIMITS", {}).items():
        if abs(values[name]) > limit:
            raise ParameterError(f"{where}.{name}: |value| must be at most {limit:g} (a "
                                 f"plausible bound), got {values[name]:g}")
    obj = cls(**values)
    validate = getattr(obj, "validate", None)
    if validate is not None:
        validate(where)
    return obj


def check_schema(data: dict[str, Any], path: Path) -> None:
    version = data.get("schema_version")
    if version != SCHEMA_VERSION:
        raise ParameterError(
            f"{path}: schema_version is {version!r}, this mjdrift reads {SCHEMA_VERSION}"
        )


def merge_overlays(*overlays: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """The overlays (``{section: {key: value}}``) merged key by key, a later one winning (new
    dicts; inputs untouched): ``--params`` then ``--set``, a sweep's ``[params]`` then a
    case's."""
    merged: dict[str, dict[str, Any]] = {}
    for overlay in overlays:
        for name, table in overlay.items():
            merged.setdefault(name, {}).update(table)
    return merged


def check_overlay(overlay: Any, where: str, sections: Mapping[str, type] | None = None) -> None:
    """Check that ``overlay`` is ``{section: {key: value}}`` naming only sections of
    ``sections`` (name -> dataclass; default: those of ``params.toml``) and keys of their
    dataclasses; the values are checked later, on load.  Raises :class:`ParameterError`
    prefixed by ``where``, listing the valid names."""
    sections = _SECTIONS if sections is None else sections
    if not isinstance(overlay, Mapping):
        raise ParameterError(f"{where}: expected a table of [section] tables, "
                             f"got {type(overlay).__name__}")
    for name, table in overlay.items():
        if name not in sections:
            raise ParameterError(f"{where}: unknown section [{name}] "
                                 f"(known: {', '.join(sections)})")
        if not isinstance(table, Mapping):
            raise ParameterError(f"{where}: [{name}] must be a table of keys, got {table!r}")
        known = [f.name for f in fields(sections[name]) if f.name != "source"]
        for key in table:
            if key not in known:
                raise ParameterError(f"{where}: unknown key {name}.{key} "
                                     f"(known keys of [{name}]: {', '.join(known)})")


def _overridden(overlay: Mapping[str, Mapping[str, Any]], *names: str) -> str:
    """`` (overridden: planner.dwell=-1)`` for the overridden keys among ``names`` (a section,
    all its keys, or ``section.key``), to append to a validation message: the value at fault
    may not be the file's."""
    items = [f"{section}.{key}={value!r}" for section, table in overlay.items()
             for key, value in table.items()
             if section in names or f"{section}.{key}" in names]
    return f" (overridden: {', '.join(items)})" if items else ""


def load_sections(path: Path, sections: dict[str, type], *,
                  overlay: Mapping[str, Mapping[str, Any]] | None = None) -> dict[str, Any]:
    """Read a versioned TOML file whose top level is exactly ``sections`` (name -> dataclass)
    plus ``schema_version``; every section built and validated by :func:`build_section`.
    ``overlay`` (``{section: {key: value}}``, names checked by :func:`check_overlay`) replaces
    single values of the file before validation."""
    overlay = overlay or {}
    if overlay:
        check_overlay(overlay, "overrides", sections)
    data = read_toml(path)
    check_schema(data, path)
    unknown = sorted(set(data) - set(sections) - {"schema_version"})
    if unknown:
        raise ParameterError(f"{path}: unknown section(s) {', '.join(unknown)}")
    built = {}
    for name, cls in sections.items():
        if name not in data:
            raise ParameterError(f"{path}: missing section [{name}]")
        where = f"{path}[{name}]"
        table = data[name]
        extra = overlay.get(name)
        if not extra:
            built[name] = build_section(cls, table, where)
            continue
        if not isinstance(table, dict) or not set(extra) <= set(table):
            build_section(cls, table, where)  # the file's own table is broken: say so
        try:
            built[name] = build_section(cls, {**table, **extra}, where)
        except ParameterError as exc:
            raise ParameterError(f"{exc}{_overridden(overlay, name)}") from None
    return built


def load_params(path: str | Path | None = None, *,
                overlay: Mapping[str, Mapping[str, Any]] | None = None) -> Params:
    """Load and validate the platform parameters (default: the packaged ``params.toml``).

    ``overlay`` (``{section: {key: value}}``, e.g. from :func:`mjdrift.cli.overrides.build_overlay`)
    is merged onto the file's values before validation; an unknown section or key raises
    :class:`ParameterError` listing the valid names.  The applied values are recorded in
    :attr:`Params.overrides`.  Without an overlay the result is exactly the file's."""
    path = Path(path) if path is not None else PARAMS_FILE
    overlay = overlay or {}
    sections = load_sections(path, _SECTIONS, overlay=overlay)
    overrides = tuple(sorted((name, key, getattr(sections[name], key))
                             for name, table in overlay.items() for key in table))
    params = Params(**sections, source=str(path), overrides=overrides)
    if params.steering.delay > 0 or params.drive.delay > 0:
        for name in ("steering", "drive"):
            delay = getattr(params, name).delay
            if delay and delay < params.sim.physics_dt:
                raise ParameterError(
                    f"{path}[{name}].delay: {delay} s is shorter than one physics step "
                    f"({params.sim.physics_dt} s); use 0 or at least one step"
                    f"{_overridden(overlay, f'{name}.delay', 'sim.physics_dt')}"
                )
    return params


def _positive(obj: Any, where: str, *names: str) -> None:
    for name in names:
        if getattr(obj, name) <= 0:
            raise ParameterError(f"{where}.{name}: must be > 0, got {getattr(obj, name)}")


def _non_negative(obj: Any, where: str, *names: str) -> None:
    for name in names:
        if getattr(obj, name) < 0:
            raise ParameterError(f"{where}.{name}: must be >= 0, got {getattr(obj, name)}")
