"""Online adaptation (mjdrift.control.adaptation, mjdrift.primitives.overlay, run --adapt):
the admission rule, the forgetting and correction rules, the overlay's persistence and its
refusal of bad input, and a short closed loop on a car with less grip."""

import dataclasses
import json
import math
import shutil

import numpy as np
import pytest

from mjdrift.control.adaptation import (
    Acceptance,
    AdaptiveLookup,
    CorrectionSettings,
    CorrectionState,
    correction_step,
    flip_weights,
    judge,
    load_adaptation_config,
)
from mjdrift.primitives import library as lib
from mjdrift.primitives.overlay import (
    Overlay,
    OverlayEntry,
    OverlayError,
    check_overlay,
    load_overlay,
    manifest_sha256,
    save_overlay,
)

BASE = lib.DEFAULT_DIR


@pytest.fixture(scope="module")
def base():
    return lib.load_library(BASE, "real")


@pytest.fixture(scope="module")
def acceptance(base):
    return Acceptance.of_library(base.provenance, 0.0)


def _as_flip(prim, seq=0, cell=None):
    """A library primitive dressed as an admitted flip (grid point = its first sample)."""
    cell = prim.grid_point if cell is None else cell
    start = tuple(float(v) for v in prim.tau[0, :3])
    info = {"adaptation": {"cell": list(cell), "seq": seq, "query": list(start)}}
    return dataclasses.replace(prim, grid_point=start, info=info)


# --- rules ----------------------------------------------------------------


def test_config_loads_and_every_key_has_a_reason():
    config = load_adaptation_config()
    assert 0 < config.lookup.forgetting <= 1 and config.lookup.cap >= 1
    from mjdrift.control.adaptation import ADAPTATION_FILE

    for line in ADAPTATION_FILE.read_text().splitlines():
        if "=" in line and not line.lstrip().startswith("#") and "schema" not in line:
            assert "#" in line, f"no reason given: {line}"


def test_admission_takes_a_library_primitive_and_refuses_a_miss(base, acceptance):
    limits = lib.ContentLimits.current(None, lib.recorded_metric(base.provenance))
    gaps = [(p, p.landing_gap(acceptance.radius)) for p in base.primitives("ccw_to_cw")]
    good = min(gaps, key=lambda x: abs(x[1]))[0]
    verdict = judge(_as_flip(good), acceptance, 0.0, limits)
    assert verdict.admitted, verdict.reason
    # The same flip landing 0.6 m further out (dx_b moved along the end circle's normal
    # enough to open the gap) is refused for its landing gap.
    far = dataclasses.replace(good, dx_b=good.dx_b + 1.0)
    miss = judge(_as_flip(far), acceptance, 0.0, limits)
    assert not miss.admitted and "landing gap" in miss.reason
    # A start far from every cell is refused too.
    assert not judge(_as_flip(good), acceptance, lib.MAX_GRID_GAP + 0.1, limits).admitted


def test_terminal_target_scales_with_grip(base, acceptance):
    prim = base.primitives("ccw_to_cw")[13]
    tau = prim.tau.copy()
    k = math.sqrt(0.8)
    tau[-1, 0] = acceptance.target[0] * k  # ends on the x0.8 car's similar target drift
    tau[-1, 2] = acceptance.target[2] * k
    tau[-1, 1] = acceptance.target[1]
    flip = _as_flip(dataclasses.replace(prim, tau=tau))
    assert judge(flip, acceptance, 0.0, None, grip=0.8).terminal_error < 1e-9
    assert judge(flip, acceptance, 0.0, None, grip=1.0).terminal_error > 0.5


def test_forgetting_weights_prefer_the_newest():
    w = flip_weights(4, 0.6)
    assert w[-1] == 1.0 and np.all(np.diff(w) > 0)
    assert w[0] == pytest.approx(0.6 ** 3)


def test_correction_is_bounded_and_steps_back():
    s = CorrectionSettings(gain=50.0, step_max=5.0, offset_max=20.0, outlier_gap=1.5,
                           deadband=0.05)
    state = CorrectionState()
    # within the deadband: nothing
    assert correction_step(state, 0.03, s).offset == 0.0
    # one bad flip moves the offset by at most step_max
    state = correction_step(state, 0.9, s)
    assert state.offset == -5.0
    # a failed flip (beyond outlier_gap) changes nothing
    assert correction_step(state, 3.0, s).offset == -5.0
    # the gap got worse since the offset moved: back to the previous offset, gain halved
    back = correction_step(state, 1.2, s)
    assert back.offset == 0.0 and back.gain_scale == 0.5
    # a flip that is no valid primitive: back to the last offset whose flip was admitted
    state = CorrectionState(offset=-8.0, good=-3.0)
    back = correction_step(state, 0.1, s, valid=False)
    assert back.offset == -3.0 and back.gain_scale == 0.5
    # after two flips at different offsets: half the secant step
    state = CorrectionState(offset=-4.0, previous=(0.0, 0.09), good=0.0)
    step = correction_step(state, 0.07, s)  # slope 0.005 m per rad/s: -0.5 * 0.07 / 0.005
    assert step.offset == pytest.approx(-4.0 - 5.0)  # -7 clipped to step_max
    state = CorrectionState(offset=-4.0, previous=(0.0, 0.1), good=0.0)
    assert correction_step(state, 0.06, s).offset == pytest.approx(-7.0)
    # never beyond offset_max
    state = CorrectionState()
    for _ in range(20):
        state = correction_step(dataclasses.replace(state, previous=None), 0.5, s)
    assert state.offset == -20.0


def test_lookup_correction_follows_the_flips_near_their_query():
    class Stub:
        method = "linear"

    look = AdaptiveLookup(Stub(), (0.4, 0.3, 0.4))
    q = np.array([1.7, -1.0, 1.7])
    resid = np.array([[0.0, 0.3, 0.5, 0.1, 0.0, 0.0, 0.0]])
    look.set_flips("ccw_to_cw", q[None, :], np.ones(1), resid, 0.05)
    near = look.correction("ccw_to_cw", q)
    assert near[1] == pytest.approx(0.3 / 1.05)
    far = look.correction("ccw_to_cw", q + np.array([0.0, 0.0, 2.0]))  # five grid steps away
    assert abs(far[1]) < 0.01
    assert look.correction("cw_to_ccw", q) is None
    look.set_grip(0.81)
    assert look.library_state((1.8, -1.0, 1.8)) == pytest.approx((2.0, -1.0, 2.0))


def test_tracked_reference_averages_the_flips_that_landed_close():
    """The reference is the library's plus the share of each close-landed flip's difference
    from it (held at its last sample beyond the flip's end); a flip that landed wide, gain 0
    or a far state leave the library's trajectory."""
    look = AdaptiveLookup(type("Stub", (), {"method": "table"})(), (0.4, 0.3, 0.4))
    q = np.array([1.7, -1.0, 1.7])
    library = np.tile(np.array([1.7, -1.0, 1.7, 80.0, 0.1]), (6, 1))
    flip = library[:4] + np.array([0.2, 0.0, 0.1, 4.0, -0.05])
    resid = np.zeros((1, 7))
    look.set_flips("ccw_to_cw", q[None, :], np.ones(1), resid, 0.05, [flip], 1.0)
    share = 1.0 / 1.05
    got = look._averaged("ccw_to_cw", q, library)
    assert got[:4] == pytest.approx(library[:4] + share * (flip - library[:4]))
    assert got[4:] == pytest.approx(library[4:] + share * (flip[-1] - library[-1]))
    far = look._averaged("ccw_to_cw", q + np.array([0.0, 0.0, 2.0]), library)
    assert np.abs(far - library).max() < 0.01 * 4.0
    look.set_flips("ccw_to_cw", q[None, :], np.ones(1), resid, 0.05, [flip], 0.0)
    assert np.array_equal(look._averaged("ccw_to_cw", q, library), library)
    look.set_flips("ccw_to_cw", q[None, :], np.ones(1), resid, 0.05, [None], 1.0)
    assert np.array_equal(look._averaged("ccw_to_cw", q, library), library)
    # smoothed: the estimator's noise in a recorded flip is averaged out, its offset kept
    noisy = library + np.random.default_rng(0).normal(0.0, 0.1, library.shape) + 0.2
    noisy = np.tile(noisy, (10, 1))
    long = np.tile(library, (10, 1))
    look.set_flips("ccw_to_cw", q[None, :], np.ones(1), resid, 0.05, [noisy], 1.0, 1)
    raw = look._averaged("ccw_to_cw", q, long) - long
    look.set_flips("ccw_to_cw", q[None, :], np.ones(1), resid, 0.05, [noisy], 1.0, 20)
    smooth = look._averaged("ccw_to_cw", q, long) - long
    assert smooth.std(axis=0).max() < 0.5 * raw.std(axis=0).min()
    assert smooth.mean(axis=0) == pytest.approx(raw.mean(axis=0), abs=0.02)


# --- persistence and bad input ----------------------------------------------------------------


def _overlay(base, tmp_path):
    entries = []
    for seq, prim in enumerate(base.primitives("ccw_to_cw")[:2] + base.primitives("cw_to_ccw")[:1]):
        entries.append(OverlayEntry(_as_flip(prim, seq), prim.grid_point, seq))
    overlay = Overlay(BASE.resolve(), manifest_sha256(BASE), entries,
                      runs=[{"command_line": ["test"]}], car={"friction_scale": 0.8})
    save_overlay(overlay, tmp_path / "ov")
    return overlay, tmp_path / "ov"


def test_overlay_round_trip_and_check(base, tmp_path):
    overlay, directory = _overlay(base, tmp_path)
    loaded = load_overlay(directory, BASE, base)
    assert [e.seq for e in loaded.entries] == [0, 1, 2]
    for a, b in zip(overlay.entries, loaded.entries, strict=True):
        assert a.cell == b.cell
        assert np.array_equal(a.primitive.tau, b.primitive.tau)
        assert a.primitive.displacement == b.primitive.displacement
    assert loaded.car == {"friction_scale": 0.8} and loaded.runs == [{"command_line": ["test"]}]
    summary = check_overlay(directory)
    assert "3 admitted flips (2/1" in summary and "matches" in summary
    # dropping an entry removes its file on the next save
    overlay.entries = overlay.entries[:1]
    save_overlay(overlay, directory)
    assert len(list((directory / "real").glob("*.json"))) == 1


def test_bad_overlays_are_refused_in_one_line(base, tmp_path):
    _, directory = _overlay(base, tmp_path)
    # a truncated file
    bad = tmp_path / "bad"
    shutil.copytree(directory, bad)
    victim = sorted((bad / "real").glob("*.json"))[0]
    victim.write_bytes(victim.read_bytes()[:100])
    with pytest.raises(OverlayError, match="sha256 does not match") as exc:
        load_overlay(bad, BASE, base)
    assert "\n" not in str(exc.value)
    # a library is not an overlay
    with pytest.raises(OverlayError, match="not an overlay"):
        load_overlay(BASE, BASE, base)
    # an overlay of another library
    other = BASE / "friction_0.8"
    with pytest.raises(OverlayError, match="another library"):
        load_overlay(directory, other)
    # a foreign cell
    manifest = json.loads((directory / lib.MANIFEST).read_text())
    forged = tmp_path / "forged"
    shutil.copytree(directory, forged)
    path = forged / manifest["files"][0]["path"]
    doc = json.loads(path.read_text())
    doc["info"]["adaptation"]["cell"] = [9.0, -1.0, 1.9]
    path.write_text(json.dumps(doc))
    lib.write_manifest(forged, manifest["provenance"], kinds=("real",))
    with pytest.raises(OverlayError, match="is not a ccw_to_cw grid point"):
        load_overlay(forged, BASE, base)


def test_cli_refuses_bad_overlay_with_exit_2(base, tmp_path, capsys):
    from mjdrift.cli.calibrate import main as calibrate
    from mjdrift.cli.run import main as run

    _, directory = _overlay(base, tmp_path)
    assert calibrate(["--check", str(directory)]) == 0
    assert "overlay of" in capsys.readouterr().out
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "a.txt").write_text("x")
    assert run(["figure8", "--adapt", "--overlay", str(junk), "--out",
                str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "not an overlay" in err
    assert run(["figure8", "--overlay", str(directory), "--out", str(tmp_path / "r2")]) == 2
    assert "--overlay is for --adapt" in capsys.readouterr().err


# --- closed loop ----------------------------------------------------------------


def test_closed_loop_adapts_to_less_grip(tmp_path, capsys):
    """Three laps of the 8-shape on a car with friction x0.8 and the nominal library: the grip
    is estimated from the sustained drift, flips are recorded and admitted, the overlay is
    written and validates, and the later flips land closer than the nominal library's do on
    this car (measured without --adapt: landing gap +0.09 m every flip, 20 laps)."""
    from mjdrift.cli.run import main as run

    out, overlay = tmp_path / "run", tmp_path / "overlay"
    code = run(["figure8", "--laps", "3", "--friction-scale", "0.8", "--adapt", "--overlay",
                str(overlay), "--out", str(out), "--quiet"])
    text = capsys.readouterr().out
    assert code == 0, text
    assert "adaptation: 6 flips recorded" in text
    report = json.loads((out / "adaptation.json").read_text())
    assert 0.75 <= report["grip_ratio"] <= 0.85
    assert report["admitted"] >= 3 and report["error"] is None
    assert all(abs(f["landing_gap"]) < 0.05 for f in report["flips"][2:])
    # the later flips were tracked with the close-landed ones averaged in: from the first
    # flip that had a close-landed one of its direction to average (the 4th or 5th here,
    # depending on how close the first flips land), every one
    assert report["references_averaged"] >= 2
    shares = [f["trajectory_share"] for f in report["flips"]]
    first = next((i for i, share in enumerate(shares) if share > 0), len(shares))
    assert first <= 4 and all(0 < share <= 1 for share in shares[first:]), shares
    assert "admitted flips" in check_overlay(overlay)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["bounded"] and summary["transitions_succeeded"] == 6
    assert all("adaptation" in tr for tr in summary["transitions"])
