"""The landing's miss of its prediction, learned on the car ([planner] landing_bias_gain).

The planner predicts where an inertia drift ends from the library (the weighted average of
the primitives' end poses, the paper's Definition 2), but the car tracking the averaged
primitive does not drive exactly the primitives it averages (the averaged reference itself
ends where predicted; the hand-over at 85 % of the flip moves the landing by 0.003-0.013 m
only). On the nominal car that is a steady miss, always the same way per direction of flip
(with the tyre contact at 0.03 s ccw_to_cw lands 0.07-0.12 m outside what is predicted and
cw_to_ccw 0.04-0.07 m inside; measured, docs/tuning.md). This keeps,
per direction of flip, a running mean of that miss in e_pos (m, > 0 outside the next circle)
and in e_dir (rad, the heading error against the next circle's tangent) and adds them to the
next predictions, so the planner chooses the moment whose *corrected* landing is best. The
heading matters because the switch trades e_pos against e_dir along the circle: on the car
whose tyre contact has a 0.03 s reference the cw_to_ccw flips land 0.04 rad straighter than
predicted, so without its e_dir miss the planner lands them 0.06 m inside (docs/tuning.md).
"""

from __future__ import annotations

from mjdrift.primitives.primitive import DIRECTIONS


class LandingBias:
    """Per-direction bias of the landing's e_pos (m) and e_dir (rad) against its prediction.

    ``gain`` in [0, 1] is the fraction of each landing's miss of its corrected prediction
    moved into the bias (0: never learned, the paper's prediction); ``limit`` (m) and
    ``dir_limit`` (rad) bound the biases, so one landing thrown by a disturbance cannot move
    the planner far."""

    def __init__(self, gain: float, limit: float, dir_limit: float):
        self.gain = gain
        self.limit = limit
        self.dir_limit = dir_limit
        self.bias = dict.fromkeys(DIRECTIONS, 0.0)  # m, e_pos
        self.dir_bias = dict.fromkeys(DIRECTIONS, 0.0)  # rad, e_dir

    def corrected(self, direction: str, e_pos: float) -> float:
        """The predicted e_pos (m) with the miss learned so far."""
        return e_pos + self.bias[direction]

    def corrected_dir(self, direction: str, e_dir: float) -> float:
        """The predicted e_dir (rad) with the miss learned so far."""
        return e_dir + self.dir_bias[direction]

    def learn(self, direction: str, corrected_prediction: float, landed: float) -> None:
        """After a hand-over: ``landed`` is its e_pos (m), ``corrected_prediction`` the
        corrected e_pos the switch was made on."""
        self.bias[direction] = _moved(self.bias[direction], self.gain,
                                      landed - corrected_prediction, self.limit)

    def learn_dir(self, direction: str, corrected_prediction: float, landed: float) -> None:
        """After a hand-over: the same for e_dir (rad)."""
        self.dir_bias[direction] = _moved(self.dir_bias[direction], self.gain,
                                          landed - corrected_prediction, self.dir_limit)


def _moved(bias: float, gain: float, miss: float, limit: float) -> float:
    return min(max(bias + gain * miss, -limit), limit)
