"""Learning a flip's feedforward from rollouts on the car (calibration step 4b).

The design model is not the car: a flip tracked from its optimum ends where the optimum
ends in reduced state, but its path drifts (the real flips of the first libraries landed a
median 0.6 m outside the next circle). The remedy here is iterative learning on the MuJoCo
car itself: a correction of the reference's wheel speed and steering, smooth in time, is
fitted to what the rollouts measure.

- **Corrections.** ``bases`` hat functions spread over the reference's samples, one weight
  per function and input: ``omega_bar += H w_omega`` (rad/s), ``delta_bar += H w_delta`` (rad),
  clipped to the actuator limits (the tail that holds the last sample holds its correction).
- **Residual.** A vector the caller measures from a rollout (calibration: the landing gap and
  the terminal miss, each in units of what acceptance allows); non-finite for a rollout that
  failed.
- **Steps.** Levenberg-Marquardt on finite differences: each weight probed once by its probe
  size (``probe_omega``, ``probe_delta``), the step ``-(J^T J + damping I)^-1 J^T e`` in probe
  units, tried at full, half and quarter length and the best of the three kept if it beats
  the last (else learning stops), so learning never returns worse than it started. One step
  costs ``2 bases + 3`` rollouts (one more for each probe whose rollout failed: it is taken
  on the other side).

Rollouts are deterministic (the guide replays to the same switch state), so the differences
are exact for the car as simulated; no model is linearised, so there is no model error left
in the learning.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Generic, TypeVar

import numpy as np

from mjdrift.params import ParameterError
from mjdrift.primitives.primitive import Primitive

__all__ = ["LearningConfig", "LearningStep", "LearnedFeedforward", "hat_basis",
           "corrected_reference", "learn_feedforward"]

Outcome = TypeVar("Outcome")

STEP_FRACTIONS = (1.0, 0.5, 0.25)  # line search along each Levenberg-Marquardt step


@dataclass(frozen=True)
class LearningConfig:
    """Feedforward learning (``calibration.toml`` [learning]; SI units)."""

    iterations: float  # Levenberg-Marquardt steps (a whole number; 0: no learning)
    bases: float  # hat functions per input over the flip (a whole number >= 2)
    probe_omega: float  # rad/s, finite-difference step of a wheel-speed weight
    probe_delta: float  # rad, finite-difference step of a steering weight
    damping: float  # Levenberg-Marquardt damping, in probe units
    gap_scale: float  # m, landing gap that weighs as much as the terminal tolerance
    speed_scale: float  # m/s, speed deviation from the reference that weighs as much

    MAX_ITERATIONS = 10

    def validate(self, where: str) -> None:
        n = self.iterations
        if n != int(n) or not 0 <= n <= self.MAX_ITERATIONS:
            raise ParameterError(f"{where}.iterations: must be a whole number in "
                                 f"[0, {self.MAX_ITERATIONS}], got {n}")
        if self.bases != int(self.bases) or not 2 <= self.bases <= 20:
            raise ParameterError(f"{where}.bases: must be a whole number in [2, 20], "
                                 f"got {self.bases}")
        for name in ("probe_omega", "probe_delta", "gap_scale", "speed_scale"):
            if not getattr(self, name) > 0:
                raise ParameterError(f"{where}.{name}: must be > 0, got {getattr(self, name)}")
        if not self.damping >= 0:
            raise ParameterError(f"{where}.damping: must be >= 0, got {self.damping}")

    @property
    def count(self) -> int:
        return int(self.iterations)

    @property
    def probes(self) -> np.ndarray:
        """Probe size of each weight: the wheel-speed weights (rad/s), then the steering's (rad)."""
        k = int(self.bases)
        return np.array([self.probe_omega] * k + [self.probe_delta] * k)


@dataclass(frozen=True)
class LearningStep:
    """One measured rollout of the learning that improved on every earlier one."""

    rollouts: int  # rollouts spent when it was measured (probes included)
    objective: float  # |residual|
    residual: tuple[float, ...]
    weights: tuple[float, ...]  # wheel-speed weights (rad/s), then steering weights (rad)


@dataclass
class LearnedFeedforward(Generic[Outcome]):
    """The best rollout found: its corrected reference, weights, residual and outcome (what
    the caller's ``evaluate`` returned), the rollouts spent, the residual learning started
    from and every improvement on the way."""

    reference: Primitive
    weights: np.ndarray
    residual: np.ndarray
    outcome: Outcome
    rollouts: int
    start_residual: np.ndarray
    history: list[LearningStep] = field(default_factory=list)

    @property
    def objective(self) -> float:
        return float(np.linalg.norm(self.residual))

    @property
    def start_objective(self) -> float:
        return float(np.linalg.norm(self.start_residual))

    @property
    def improved(self) -> bool:
        """True if a corrected reference did better than the one learning started from."""
        return bool(np.any(self.weights != 0.0))


def hat_basis(samples: int, bases: int) -> np.ndarray:
    """(samples, bases) hat functions with peaks spread evenly from the first to the last
    sample; each row sums to 1 (a constant weight is a constant correction)."""
    if samples < 2 or bases < 2:
        raise ValueError(f"need >= 2 samples and bases, got {samples}, {bases}")
    t = np.linspace(0.0, 1.0, samples)[:, None]
    peaks = np.linspace(0.0, 1.0, bases)[None, :]
    return np.clip(1.0 - np.abs(t - peaks) * (bases - 1), 0.0, None)


def corrected_reference(reference: Primitive, weights: np.ndarray, basis: np.ndarray,
                        omega_max: float, max_angle: float) -> Primitive:
    """``reference`` with ``basis @ weights`` added to its wheel speed (rad/s, first half of
    ``weights``) and steering (rad, second half), clipped to [0, omega_max], [-max_angle,
    max_angle]."""
    k = basis.shape[1]
    tau = reference.tau.copy()
    tau[:, 3] = np.clip(tau[:, 3] + basis @ weights[:k], 0.0, omega_max)
    tau[:, 4] = np.clip(tau[:, 4] + basis @ weights[k:], -max_angle, max_angle)
    return dataclasses.replace(reference, tau=tau)


def learn_feedforward(reference: Primitive,
                      evaluate: Callable[[Primitive], tuple[np.ndarray, Outcome]],
                      config: LearningConfig, omega_max: float, max_angle: float,
                      start: tuple[np.ndarray, Outcome] | None = None
                      ) -> LearnedFeedforward[Outcome]:
    """Fit the corrections of ``reference`` that minimise |residual| (module doc).

    ``evaluate(reference)`` runs one rollout of a reference and returns (residual, outcome);
    ``start`` is that of ``reference`` itself when the caller has it (saves a rollout).
    Actuator limits: ``omega_max`` (rad/s), ``max_angle`` (rad)."""
    basis = hat_basis(reference.T, int(config.bases))
    probes = config.probes
    spent = 0

    def measure(weights: np.ndarray) -> tuple[np.ndarray, Outcome]:
        nonlocal spent
        spent += 1
        residual, outcome = evaluate(
            corrected_reference(reference, weights, basis, omega_max, max_angle))
        return np.asarray(residual, float), outcome

    weights = np.zeros(len(probes))
    if start is None:
        residual, outcome = measure(weights)
    else:
        residual, outcome = np.asarray(start[0], float), start[1]
    best = LearnedFeedforward(reference, weights, residual, outcome, spent, residual)
    if not np.all(np.isfinite(residual)):
        return best  # nothing to differentiate from
    for _ in range(config.count):
        jacobian = np.empty((len(residual), len(probes)))
        for j, probe in enumerate(probes):
            trial = best.weights.copy()
            trial[j] += probe
            r_j, _ = measure(trial)
            if not np.all(np.isfinite(r_j)):
                trial[j] -= 2.0 * probe  # a failed probe: the other side
                r_j, _ = measure(trial)
                jacobian[:, j] = (best.residual - r_j) / probe if np.all(
                    np.isfinite(r_j)) else 0.0
            else:
                jacobian[:, j] = (r_j - best.residual) / probe
        scaled = jacobian * probes  # columns per probe: the damping is in probe units
        normal = scaled.T @ scaled + config.damping * np.eye(len(probes))
        step = -np.linalg.solve(normal, scaled.T @ best.residual) * probes
        tried = []
        for fraction in STEP_FRACTIONS:
            trial = best.weights + fraction * step
            r_t, o_t = measure(trial)
            if np.all(np.isfinite(r_t)):
                tried.append((float(np.linalg.norm(r_t)), fraction, trial, r_t, o_t))
        if not tried or min(tried, key=lambda c: c[0])[0] >= best.objective:
            break  # no step length helps: a local minimum of the measured residual
        _, _, trial, r_t, o_t = min(tried, key=lambda c: c[0])
        best = LearnedFeedforward(corrected_reference(reference, trial, basis, omega_max,
                                                      max_angle),
                                  trial, r_t, o_t, spent, best.start_residual, best.history)
        best.history.append(LearningStep(spent, best.objective,
                                         tuple(float(v) for v in best.residual),
                                         tuple(float(v) for v in best.weights)))
    best.rollouts = spent
    return best
