"""The landing's miss of its prediction, learned on the car ([planner] landing_bias_gain).

The planner predicts where an inertia drift ends from the library (the weighted average of
the primitives' end poses, the paper's Definition 2), but the car tracking the averaged
primitive does not drive exactly the primitives it averages (the averaged reference itself
ends where predicted; the hand-over at 85 % of the flip moves the landing by 0.003-0.013 m
only). On the nominal car that is a steady miss: each flip lands 0.08-0.13 m further out of
the next circle than predicted, always the same way (measured, docs/tuning.md). This keeps,
per direction of flip, a running mean of that miss in e_pos (m, > 0 outside the next circle)
and adds it to the next predictions, so the planner chooses the moment whose *corrected*
landing is best.
"""

from __future__ import annotations

from mjdrift.primitives.primitive import DIRECTIONS


class LandingBias:
    """Per-direction bias (m) of the landing's e_pos against its prediction.

    ``gain`` in [0, 1] is the fraction of each landing's miss of its corrected prediction
    moved into the bias (0: never learned, the paper's prediction); ``limit`` (m) bounds the
    bias, so one landing thrown by a disturbance cannot move the planner far."""

    def __init__(self, gain: float, limit: float):
        self.gain = gain
        self.limit = limit
        self.bias = dict.fromkeys(DIRECTIONS, 0.0)

    def corrected(self, direction: str, e_pos: float) -> float:
        """The predicted e_pos (m) with the miss learned so far."""
        return e_pos + self.bias[direction]

    def learn(self, direction: str, corrected_prediction: float, landed: float) -> None:
        """After a hand-over: ``landed`` is its e_pos (m), ``corrected_prediction`` the
        corrected e_pos the switch was made on."""
        bias = self.bias[direction] + self.gain * (landed - corrected_prediction)
        self.bias[direction] = min(max(bias, -self.limit), self.limit)
