"""Sensing profiles (``config/sensing.toml``): what the controller is told about the car.

A profile is either ``true_state`` (the simulator's true state, no estimation) or ``pose``: a
planar pose (x, y, psi) measured at ``rate_hz``, ``latency_ms`` late, with Gaussian noise of
std ``pos_noise_std`` (m per axis) and ``yaw_noise_std`` (rad), each frame lost with
``drop_probability``; the controller then sees the Kalman estimate
(:class:`mjdrift.sim.estimation.Sensor`). A pose profile may add a chassis IMU (all of
``IMU_KEYS``): a gyro with white noise of density ``gyro_noise_density`` (rad/s/sqrt(Hz)) and
a bias random walk of ``gyro_bias_walk`` (rad/s/sqrt(s)), whose yaw rate the filter fuses, and
an accelerometer likewise (m/s^2/sqrt(Hz), m/s^2/sqrt(s)), read but not fused. The file is
validated on load: a missing or unknown
key, a wrong type or an out-of-range value raises :class:`SensingError`, one line naming the
file and the key. The sources of the values are in the file's comments and docs/sensing.md.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from mjdrift.params import CONFIG_DIR

SENSING_FILE = CONFIG_DIR / "sensing.toml"
SCHEMA_VERSION = 1
KINDS = ("true_state", "pose")
IDEAL, DEGRADED = "ideal", "degraded"  # no sensing; the former --noise
POSE_KEYS = ("pos_noise_std", "yaw_noise_std", "rate_hz", "latency_ms", "drop_probability")
IMU_KEYS = ("gyro_noise_density", "gyro_bias_walk", "accel_noise_density", "accel_bias_walk")
# Plausible bounds (inclusive) of the pose and IMU keys.
LIMITS = {"pos_noise_std": (0.0, 1.0), "yaw_noise_std": (0.0, 1.0), "rate_hz": (1.0, 10_000.0),
          "latency_ms": (0.0, 500.0), "drop_probability": (0.0, 0.99),
          "gyro_noise_density": (0.0, 1.0), "gyro_bias_walk": (0.0, 1.0),
          "accel_noise_density": (0.0, 10.0), "accel_bias_walk": (0.0, 10.0)}


class SensingError(ValueError):
    """A sensing file or profile name that cannot be used (one line)."""


@dataclass(frozen=True)
class SensingProfile:
    """One ``[profile.NAME]`` of the sensing file (units: m, rad, Hz, ms)."""

    name: str
    kind: str
    description: str = ""
    pos_noise_std: float = 0.0
    yaw_noise_std: float = 0.0
    rate_hz: float = 0.0
    latency_ms: float = 0.0
    drop_probability: float = 0.0
    imu: bool = False  # a chassis IMU (the IMU_KEYS given)
    gyro_noise_density: float = 0.0
    gyro_bias_walk: float = 0.0
    accel_noise_density: float = 0.0
    accel_bias_walk: float = 0.0

    @property
    def estimated(self) -> bool:
        """The controller sees a Kalman estimate (a pose profile), not the true state."""
        return self.kind == "pose"

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready values (summary.json's ``config.sensing``)."""
        out = asdict(self)
        for key in (() if self.estimated else POSE_KEYS) + (() if self.imu else IMU_KEYS):
            del out[key]
        return out


def load_sensing(path: str | Path | None = None) -> dict[str, SensingProfile]:
    """The profiles of the sensing file (default the packaged ``sensing.toml``) by name."""
    path = Path(path) if path is not None else SENSING_FILE
    try:
        with path.open("rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise SensingError(f"sensing file not found: {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise SensingError(f"{path}: not valid TOML ({exc})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SensingError(f"{path}: cannot read ({exc})") from None
    return profiles_from_dict(data, str(path))


def profiles_from_dict(data: dict[str, Any], source: str = "<memory>"
                       ) -> dict[str, SensingProfile]:
    """:func:`load_sensing` on a parsed file."""
    def fail(where: str, message: str) -> SensingError:
        return SensingError(f"{source}: {where}: {message}")

    unknown = sorted(set(data) - {"schema_version", "profile"})
    if unknown:
        raise fail(unknown[0], "unknown key (valid: schema_version, profile)")
    if data.get("schema_version") != SCHEMA_VERSION:
        raise fail("schema_version", f"must be {SCHEMA_VERSION}, got "
                                     f"{data.get('schema_version')!r}")
    tables = data.get("profile")
    if not isinstance(tables, dict) or not tables:
        raise fail("profile", "missing: at least one [profile.NAME] table")
    profiles = {}
    for name, table in tables.items():
        where = f"[profile.{name}]"
        if not isinstance(table, dict):
            raise fail(where, f"expected a table, got {type(table).__name__}")
        kind = table.get("kind")
        if kind not in KINDS:
            raise fail(f"{where} kind", f"must be one of {', '.join(KINDS)}, got {kind!r}")
        allowed = ("kind", "description", *(POSE_KEYS + IMU_KEYS if kind == "pose" else ()))
        extra = sorted(set(table) - set(allowed))
        if extra:
            raise fail(f"{where} {extra[0]}", f"unknown key for kind {kind!r} "
                                              f"(valid: {', '.join(allowed)})")
        description = table.get("description", "")
        if not isinstance(description, str):
            raise fail(f"{where} description", f"must be a string, got {description!r}")
        values: dict[str, float] = {}
        imu = kind == "pose" and any(key in table for key in IMU_KEYS)
        if kind == "pose":
            for key in POSE_KEYS + (IMU_KEYS if imu else ()):
                if key not in table:
                    raise fail(f"{where} {key}", "missing" + (
                        " (an IMU needs all of " + ", ".join(IMU_KEYS) + ")"
                        if key in IMU_KEYS else ""))
                value, (low, high) = table[key], LIMITS[key]
                if isinstance(value, bool) or not isinstance(value, int | float) \
                        or not math.isfinite(value) or not low <= value <= high:
                    raise fail(f"{where} {key}", f"must be a number in [{low:g}, {high:g}], "
                                                 f"got {value!r}")
                values[key] = float(value)
        profiles[name] = SensingProfile(name=name, kind=kind, description=description,
                                        imu=imu, **values)
    for required in (IDEAL, DEGRADED):
        if required not in profiles:
            raise fail(f"[profile.{required}]", "missing (the default and the former --noise)")
    return profiles


def profile(name: str | SensingProfile, path: str | Path | None = None) -> SensingProfile:
    """The profile ``name`` of the sensing file (a profile is returned as it is)."""
    if isinstance(name, SensingProfile):
        return name
    profiles = load_sensing(path)
    if name not in profiles:
        raise SensingError(f"unknown sensing profile {name!r} (valid: "
                           f"{', '.join(profiles)})")
    return profiles[name]


def profile_names(path: str | Path | None = None) -> tuple[str, ...]:
    """The names of the sensing file's profiles."""
    return tuple(load_sensing(path))


def resolve(sensing: str | SensingProfile | None, noise: bool) -> SensingProfile:
    """The profile of ``sensing``, or without one of ``noise`` (True: ``degraded``, the
    former --noise; False: ``ideal``). Both given and disagreeing is a SensingError."""
    if sensing is None:
        return profile(DEGRADED if noise else IDEAL)
    chosen = profile(sensing)
    if noise and not chosen.estimated:
        raise SensingError(f"noise=True contradicts sensing profile {chosen.name!r} "
                           f"(the true state): give one of them")
    return chosen
