"""The paper's state machine and the additions (mjdrift.control.planner_variants): the overlays, the
switches they set in the planner, and clear errors for unknown names and bad files."""

import pytest

from mjdrift.control.planner_variants import load_additions, planner_overlay, variant_overlay
from mjdrift.params import ParameterError, load_params

NAMES = ("dwell", "approach", "local_minimum", "fallback", "late_handover", "state_filter",
         "grip_similarity", "landing_bias")


def test_every_addition_is_listed_and_tuned_is_the_parameter_file():
    assert tuple(a.name for a in load_additions()) == NAMES
    assert variant_overlay("tuned") == {}
    assert load_params(overlay=variant_overlay("tuned")) == load_params()


def test_paper_switches_every_addition_off():
    p = load_params(overlay=variant_overlay("paper")).planner
    tuned = load_params().planner
    assert (tuned.switch_at_minimum and tuned.fallback and tuned.wait_for_settled
            and tuned.grip_similarity)
    assert not (p.switch_at_minimum or p.fallback or p.wait_for_settled or p.grip_similarity)
    assert (p.dwell, p.approach_offset, p.approach_gain, p.handover_min_fraction,
            p.state_filter, p.tracking_yaw_gain, p.tracking_rate_scale,
            p.tracking_error_filter, p.landing_bias_gain) == (
        0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0)
    assert tuned.landing_bias_gain > 0
    # What the machine shares with tuned is untouched: the thresholds of its own rules.
    assert (p.end_error, p.handover_e_slip, p.init_e_pos) == (
        tuned.end_error, tuned.handover_e_slip, tuned.init_e_pos)


def test_one_addition_off_or_on():
    off = load_params(overlay=variant_overlay("tuned-state_filter")).planner
    assert off.state_filter == 0.0 and off.switch_at_minimum
    on = load_params(overlay=variant_overlay("paper+state_filter+dwell")).planner
    assert on.state_filter == load_params().planner.state_filter
    assert on.dwell == load_params().planner.dwell and on.wait_for_settled
    assert not on.switch_at_minimum


@pytest.mark.parametrize("spec, message", [
    ("fancy", "expected 'tuned' or 'paper'"),
    ("tuned+approach", "expected 'tuned' or 'paper'"),
    ("paper-approach", "expected 'tuned' or 'paper'"),
    ("tuned-warp", "unknown planner addition"),
])
def test_bad_variant_names(spec, message):
    with pytest.raises(ValueError, match=message):
        variant_overlay(spec)
    with pytest.raises(ValueError, match="unknown planner"):
        planner_overlay("fancy")


def test_a_switch_takes_a_boolean_only():
    with pytest.raises(ParameterError, match=r"fallback: expected true or false, got 1"):
        load_params(overlay={"planner": {"fallback": 1}})


@pytest.mark.parametrize("text, message", [
    ('schema_version = 1\n[x]\ndescription = "d"\noff = { nokey = 0.0 }\n', "not a .planner. key"),
    ('schema_version = 1\n[x]\ndescription = "d"\noff = { fallback = 0.0 }\n', "true or false"),
    ('schema_version = 1\n[x]\ndescription = "d"\noff = { dwell = true }\n', "a number"),
    ('schema_version = 1\n[x]\noff = { dwell = 0.0 }\n', "exactly a description and an off"),
    ('[x]\ndescription = "d"\noff = { dwell = 0.0 }\n', "schema_version"),
])
def test_a_bad_variants_file_names_the_problem(tmp_path, text, message):
    path = tmp_path / "planner_variants.toml"
    path.write_text(text)
    with pytest.raises(ParameterError, match=message):
        load_additions(path)
