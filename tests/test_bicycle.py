"""Tests of the bicycle design model: backends, symmetry, equilibria, integration, files."""

from __future__ import annotations

import dataclasses
import math
import tomllib

import casadi as ca
import numpy as np
import pytest

from mjdrift.design import bicycle as bk
from mjdrift.params import BICYCLE_FILE, ParameterError

# A fixed parameter set for tests of the file format and the tyre curve's shape, so they do
# not depend on what scripts/identify.py last wrote into the shipped file.
_REFERENCE = """schema_version = 1

[bicycle]
mass = 3.0
yaw_inertia = 0.045
lf = 0.15
lr = 0.15
wheel_radius = 0.05
B = 6.0
C = 1.6
D = 0.37
E = 1.0
gravity = 9.81
slip_eps = 0.05
max_steer = 0.45
omega_max = 200.0

[provenance]
source = "tests/test_bicycle.py reference set"
"""


@pytest.fixture(scope="module")
def p() -> bk.BicycleParams:
    """The shipped (identified) design model."""
    return bk.load_bicycle()


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> bk.BicycleParams:
    path = tmp_path_factory.mktemp("bicycle") / "reference.toml"
    path.write_text(_REFERENCE)
    return bk.load_bicycle(path)


def _random_points(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    states = np.column_stack([
        rng.uniform(-3.0, 3.0, n),  # r
        rng.uniform(-1.5, 1.5, n),  # beta
        rng.uniform(0.3, 3.0, n),  # V
    ])  # fmt: skip
    inputs = np.column_stack([rng.uniform(-0.45, 0.45, n), rng.uniform(0.0, 200.0, n)])
    return states, inputs


# ---------------------------------------------------------------------------- backends


def test_numpy_and_casadi_agree(p):
    states, inputs = _random_points(50)
    f = bk.casadi_function(p)
    x, u = ca.MX.sym("x", 3), ca.MX.sym("u", 2)
    f_mx = ca.Function("f_mx", [x, u], [bk.reduced_dynamics(x, u, p)])
    X, U = ca.SX.sym("X", 6), ca.SX.sym("U", 2)
    g = ca.Function("g", [X, U], [bk.full_dynamics(X, U, p)])
    rng = np.random.default_rng(1)
    for s, i in zip(states, inputs, strict=True):
        ref = bk.reduced_dynamics(s, i, p)
        assert ref.shape == (3,)
        np.testing.assert_allclose(np.asarray(f(s, i)).ravel(), ref, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(np.asarray(f_mx(s, i)).ravel(), ref, rtol=1e-9, atol=1e-9)
        full = np.concatenate([rng.normal(size=2), [rng.uniform(-3, 3)], s])
        full = bk.full_from_reduced(full[:3], s)
        np.testing.assert_allclose(
            np.asarray(g(full, i)).ravel(), bk.full_dynamics(full, i, p), rtol=1e-9, atol=1e-9
        )


def test_casadi_function_signature(p):
    f = bk.casadi_function(p)
    assert f.name() == "rbv"
    assert f.size_in(0) == (3, 1) and f.size_in(1) == (2, 1) and f.size_out(0) == (3, 1)
    # Lists of SX scalars work as well as SX vectors.
    x = ca.SX.sym("x", 3)
    out = bk.reduced_dynamics([x[0], x[1], x[2]], [0.1, 50.0], p)
    assert isinstance(out, ca.SX) and out.shape == (3, 1)


def test_numpy_vectorised_matches_loop(p):
    states, inputs = _random_points(20, seed=2)
    batch = bk.reduced_dynamics(states, inputs, p)
    assert batch.shape == (20, 3)
    loop = np.array([bk.reduced_dynamics(s, i, p) for s, i in zip(states, inputs, strict=True)])
    np.testing.assert_allclose(batch, loop, rtol=1e-14, atol=1e-14)
    # Inputs broadcast against a batch of states.
    np.testing.assert_allclose(
        bk.reduced_dynamics(states, inputs[0], p),
        np.array([bk.reduced_dynamics(s, inputs[0], p) for s in states]),
        rtol=1e-14,
        atol=1e-14,
    )


def test_bad_shapes_raise(p):
    with pytest.raises(ValueError, match="state"):
        bk.reduced_dynamics([1.0, 0.5], [0.1, 50.0], p)
    with pytest.raises(ValueError, match="inputs"):
        bk.reduced_dynamics(ca.SX.sym("x", 3), ca.SX.sym("u", 3), p)


def test_mirror_symmetry(p):
    states, inputs = _random_points(50, seed=3)
    mirror_s = states * np.array([-1.0, -1.0, 1.0])
    mirror_u = inputs * np.array([-1.0, 1.0])
    f = bk.reduced_dynamics(states, inputs, p)
    fm = bk.reduced_dynamics(mirror_s, mirror_u, p)
    np.testing.assert_allclose(fm, f * np.array([-1.0, -1.0, 1.0]), rtol=1e-12, atol=1e-12)


def test_linearize_matches_finite_differences(p):
    eq = bk.drift_equilibrium(p, -1.0, R=1.0)
    a, b = bk.linearize(p, eq.state, eq.inputs)
    assert a.shape == (3, 3) and b.shape == (3, 2)
    h = 1e-6
    for k in range(3):
        dx = np.zeros(3)
        dx[k] = h
        fd = (bk.reduced_dynamics(eq.state + dx, eq.inputs, p)
              - bk.reduced_dynamics(eq.state - dx, eq.inputs, p)) / (2 * h)  # fmt: skip
        np.testing.assert_allclose(a[:, k], fd, rtol=1e-5, atol=1e-6)
    for k in range(2):
        du = np.zeros(2)
        du[k] = h
        fd = (bk.reduced_dynamics(eq.state, eq.inputs + du, p)
              - bk.reduced_dynamics(eq.state, eq.inputs - du, p)) / (2 * h)  # fmt: skip
        np.testing.assert_allclose(b[:, k], fd, rtol=1e-5, atol=1e-6)


# ---------------------------------------------------------------------------- tyre


def test_tyre_force_at_lock_is_finite_braking(reference):
    p = reference
    fz_f, fz_r = bk.normal_loads(p)
    assert fz_f + fz_r == pytest.approx(p.mass * p.gravity)
    for vx, vy in [(2.0, 0.0), (1.5, 0.8), (0.3, -1.0), (1e-3, 0.0)]:
        fx, fy = bk.wheel_force(vx, vy, 0.0, fz_r, p)
        assert np.isfinite(fx) and np.isfinite(fy)
        # Opposes the contact velocity (dissipates energy) and is almost pure sliding friction.
        assert fx * vx + fy * vy < 0
        f = np.array([fx, fy])
        v = np.array([vx, vy])
        if np.linalg.norm(v) > 0.1:
            assert np.dot(f, v) / (np.linalg.norm(f) * np.linalg.norm(v)) == pytest.approx(-1.0)
            assert np.linalg.norm(f) == pytest.approx(bk.friction_limit(p) * fz_r, rel=1e-3)
    # Whole car at lock: speed decreases.
    _r, _b, vdot = bk.reduced_dynamics([0.0, 0.2, 2.0], [0.0, 0.0], p)
    assert vdot < -0.3 * p.D * p.gravity


def test_tyre_force_zero_at_pure_rolling_and_drives_when_spinning(p):
    fx, fy = bk.wheel_force(2.0, 0.0, 2.0 / p.wheel_radius, 10.0, p)
    assert abs(fx) < 1e-3 and abs(fy) < 1e-12
    fx, _ = bk.wheel_force(2.0, 0.0, 3.0 / p.wheel_radius, 10.0, p)
    assert fx > 0  # wheel spinning faster than the ground: forward traction


def test_friction_stays_positive_at_large_slip(p):
    s = np.logspace(-3, 6, 200)
    mu = bk.magic_formula(s, p)
    assert np.all(mu > 0)
    assert mu[-1] == pytest.approx(bk.friction_limit(p), rel=1e-5)
    assert bk.friction_limit(p) > 0.9 * p.D


# ---------------------------------------------------------------------------- equilibria


@pytest.mark.parametrize("beta", [-1.3, -1.0, -0.7, 0.7, 1.0, 1.3])
def test_equilibrium_on_unit_circle(p, beta):
    eq = bk.drift_equilibrium(p, beta, R=1.0)
    assert eq.exact and eq.residual < 1e-8
    assert eq.beta == beta
    assert eq.radius == pytest.approx(1.0, rel=1e-12)
    assert eq.r == pytest.approx(-math.copysign(1.0, beta) * eq.V / 1.0)
    assert abs(eq.delta) <= p.max_steer and 0.0 <= eq.omega <= p.omega_max
    assert eq.omega * p.wheel_radius > eq.V  # wheels spin faster than the car moves: a drift
    assert np.linalg.norm(bk.reduced_dynamics(eq.state, eq.inputs, p)) < 1e-8
    mirror = bk.drift_equilibrium(p, -beta, R=1.0)
    assert mirror == eq.mirrored()


@pytest.mark.parametrize("V", [1.5, 1.9, 2.3])
@pytest.mark.parametrize("beta", [-1.3, -1.0, -0.7])
def test_equilibrium_at_given_speed(p, V, beta):
    try:
        eq = bk.drift_equilibrium(p, beta, V=V)
    except bk.NoEquilibriumError as exc:  # acceptable, but it must say what was asked
        assert f"V={V:g}" in str(exc) and "closest found" in str(exc)
        return
    assert eq.exact and eq.residual < 1e-8 and eq.V == V and eq.r > 0
    assert abs(eq.delta) <= p.max_steer and 0.0 <= eq.omega <= p.omega_max
    # Same drift asked for by its yaw rate.
    again = bk.drift_equilibrium(p, beta, r=eq.r)
    assert again.V == pytest.approx(V, rel=1e-8)
    assert again.omega == pytest.approx(eq.omega, rel=1e-6)


def test_no_equilibrium_raises_clearly(p):
    # beta = 1.5 on a 1 m circle needs omega ~ V / (Rw cos beta) ~ 500 rad/s > omega_max.
    with pytest.raises(bk.NoEquilibriumError, match=r"beta=1\.5.*R=1.*closest found") as exc:
        bk.drift_equilibrium(p, 1.5, R=1.0)
    assert "omega=200" in str(exc.value)
    slow = dataclasses.replace(p, omega_max=60.0)
    with pytest.raises(bk.NoEquilibriumError, match="omega <= 60"):
        bk.drift_equilibrium(slow, -1.0, R=1.0)
    # The quoted closest point is in the requested (counter-clockwise) direction.
    with pytest.raises(bk.NoEquilibriumError, match=r"closest found: r=10 "):
        bk.drift_equilibrium(p, -1.0, r=10.0)


def test_overdetermined_paper_target(p):
    eq = bk.drift_equilibrium(p, 1.0, r=-1.9, V=1.9)
    assert not eq.exact and eq.residual > 1e-4
    assert (eq.r, eq.beta, eq.V) == (-1.9, 1.0, 1.9)
    assert abs(eq.delta) <= p.max_steer and 0.0 <= eq.omega <= p.omega_max
    res = np.linalg.norm(bk.reduced_dynamics(eq.state, eq.inputs, p))
    assert res == pytest.approx(eq.residual)
    # Least squares: nearby inputs do no better.
    for dd, dw in [(1e-3, 0), (-1e-3, 0), (0, 0.1), (0, -0.1)]:
        other = bk.reduced_dynamics(eq.state, eq.inputs + np.array([dd, dw]), p)
        assert np.linalg.norm(other) >= res - 1e-12
    by_radius = bk.drift_equilibrium(p, 1.0, V=1.9, R=1.0)
    assert by_radius.r == pytest.approx(-1.9) and by_radius.residual == pytest.approx(eq.residual)
    assert bk.drift_equilibrium(p, -1.0, r=1.9, V=1.9) == eq.mirrored()


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"beta": 0.0, "R": 1.0}, "nonzero"),
        ({"beta": float("nan"), "R": 1.0}, "finite"),
        ({"beta": 2.0, "R": 1.0}, "pi/2"),
        ({"beta": -1.0}, "exactly one"),
        ({"beta": -1.0, "V": 1.9, "R": 1.0, "r": 1.9}, "exactly one"),
        ({"beta": -1.0, "V": -1.0}, "V must be > 0"),
        ({"beta": -1.0, "R": 0.0}, "R must be > 0"),
        ({"beta": -1.0, "R": float("inf")}, "finite"),
        ({"beta": -1.0, "r": -1.9}, "opposite sign"),
        ({"beta": -1.0, "V": "fast"}, "real number"),
    ],
)
def test_equilibrium_argument_validation(p, kwargs, match):
    with pytest.raises(ValueError, match=match):
        bk.drift_equilibrium(p, **kwargs)


# ---------------------------------------------------------------------------- integration


def _rk4(f, x0: np.ndarray, dt: float, steps: int) -> np.ndarray:
    out = [x0]
    x = x0
    for _ in range(steps):
        k1 = f(x)
        k2 = f(x + 0.5 * dt * k1)
        k3 = f(x + 0.5 * dt * k2)
        k4 = f(x + dt * k3)
        x = x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        out.append(x)
    return np.array(out)


def test_reduced_and_full_models_give_the_same_trajectory(p):
    pose0 = np.array([0.3, -0.2, 0.4])
    s0 = np.array([1.5, -0.8, 1.8])
    t = np.arange(2001) * 1e-3

    def inputs(time: float) -> np.ndarray:  # a time-varying command exercises both models
        return np.array([0.15 + 0.1 * math.sin(3 * time), 80.0 + 20.0 * math.cos(2 * time)])

    def reduced_rhs(z: np.ndarray, time: float) -> np.ndarray:
        return np.concatenate([bk.pose_kinematics(z[2], z[3:]),
                               bk.reduced_dynamics(z[3:], inputs(time), p)])  # fmt: skip

    def full_rhs(X: np.ndarray, time: float) -> np.ndarray:
        return bk.full_dynamics(X, inputs(time), p)

    dt = t[1]
    # RK4 with the time carried in the state (last element) keeps the stages consistent.
    red = _rk4(lambda z: np.append(reduced_rhs(z[:-1], z[-1]), 1.0),
               np.concatenate([pose0, s0, [0.0]]), dt, len(t) - 1)  # fmt: skip
    full = _rk4(lambda z: np.append(full_rhs(z[:-1], z[-1]), 1.0),
                np.append(bk.full_from_reduced(pose0, s0), 0.0), dt, len(t) - 1)  # fmt: skip
    red, full = red[:, :-1], full[:, :-1]
    assert np.max(np.abs(red[:, 3:] - bk.reduced_from_full(full))) < 1e-6
    assert np.max(np.abs(red[:, :3] - full[:, :3])) < 1e-6
    assert np.ptp(red[:, 4]) > 0.1  # sideslip actually moved: not a trivial trajectory


def test_reduced_from_full_round_trip():
    rng = np.random.default_rng(4)
    poses = np.column_stack([rng.normal(size=(30, 2)), rng.uniform(-10, 10, 30)])
    states = np.column_stack([rng.normal(size=30), rng.uniform(-3.1, 3.1, 30),
                              rng.uniform(0.1, 3.0, 30)])  # fmt: skip
    X = bk.full_from_reduced(poses, states)
    assert X.shape == (30, 6)
    np.testing.assert_allclose(bk.reduced_from_full(X), states, rtol=1e-12, atol=1e-12)
    # beta wraps into (-pi, pi] whatever the yaw.
    beta = bk.reduced_from_full([0, 0, 3.0, math.cos(-3.0), math.sin(-3.0), 0.0])[1]
    assert beta == pytest.approx(-6.0 + 2 * math.pi)
    # Pose kinematics = velocity of the full state.
    np.testing.assert_allclose(
        bk.pose_kinematics(poses[:, 2], states), X[:, [3, 4, 5]], rtol=1e-12, atol=1e-12
    )


# ---------------------------------------------------------------------------- files


def test_shipped_file_loads(p):
    params, provenance = bk.load_bicycle_file()
    assert params == p
    assert 0.2 < p.D < 0.6 and 2.0 < p.mass < 5.0 and p.omega_max == 200.0
    assert "identify" in provenance["source"]
    with BICYCLE_FILE.open("rb") as fh:
        assert tomllib.load(fh)["schema_version"] == 1


_GOOD = _REFERENCE


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda t: t.replace("mass = 3.0\n", ""), r"missing key\(s\) mass"),
        (lambda t: t.replace("mass = 3.0", 'mass = "heavy"'), r"mass: expected a number"),
        (lambda t: t.replace("mass = 3.0", "mass = -3.0"), r"mass: must be finite and > 0"),
        (lambda t: t.replace("D = 0.37", "D = 0.0"), r"\.D: must be"),
        (lambda t: t.replace("E = 1.0", "E = 1.5"), r"\.E: must be"),
        (lambda t: t.replace("mass = 3.0", "mass = 3.0\nwings = 2"), r"unknown key\(s\) wings"),
        (lambda t: t.replace("mass = 3.0", "mass = 3.0 ="), "not valid TOML"),
        (lambda t: t.replace("schema_version = 1", "schema_version = 2"), "schema_version"),
        (lambda t: t.replace("[bicycle]", "[bike]"), "unknown top-level"),
        (lambda t: t + "operator = true\n", r"provenance\]\.operator"),
    ],
)
def test_bad_files_raise(tmp_path, edit, match):
    path = tmp_path / "bicycle.toml"
    path.write_text(edit(_GOOD))
    with pytest.raises(ParameterError, match=match) as exc:
        bk.load_bicycle(path)
    assert str(path) in str(exc.value)


def test_missing_file_raises(tmp_path):
    path = tmp_path / "nope.toml"
    with pytest.raises(ParameterError, match="not found") as exc:
        bk.load_bicycle(path)
    assert str(path) in str(exc.value)


def test_save_load_round_trip(tmp_path, reference):
    params = dataclasses.replace(reference, B=1 / 3, C=2.0000000000000004, yaw_inertia=1e-5)
    provenance = {
        "source": 'identify.py "run 3"\\ with\ttab\nand newline, \u00e9, \x01',
        "rmse": 0.0123456789012345,
        "samples": 1200,
        "odd key": "x",
    }
    path = bk.save_bicycle(params, tmp_path / "sub" / "bicycle.toml", provenance)
    text = path.read_text()
    assert text.startswith("#") and "scripts/identify.py" in text.splitlines()[0]
    loaded, prov = bk.load_bicycle_file(path)
    assert loaded == params  # floats bit-exact through repr
    assert prov == provenance
    assert sorted(f.name for f in path.parent.iterdir()) == ["bicycle.toml"]  # no temp left


def test_save_rejects_bad_values(tmp_path, p):
    path = tmp_path / "bicycle.toml"
    with pytest.raises(ParameterError, match="mass"):
        bk.save_bicycle(dataclasses.replace(p, mass=0.0), path, {})
    with pytest.raises(ParameterError, match="provenance.flag"):
        bk.save_bicycle(p, path, {"flag": True})
    with pytest.raises(ParameterError, match="provenance.bad"):
        bk.save_bicycle(p, path, {"bad": float("nan")})
    assert not path.exists() and list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------------------- double track


@pytest.fixture(scope="module")
def double(reference) -> bk.BicycleParams:
    """A double track with load transfer and a rear tyre of its own."""
    return dataclasses.replace(reference, track=0.24, cg_height=0.072, B_rear=20.0,
                               C_rear=1.2, D_rear=0.39, E_rear=0.8)


def test_single_track_file_reads_and_writes_without_the_double_track_keys(tmp_path, reference):
    assert reference.single_track and reference.rear_tyre == reference.front_tyre
    path = bk.save_bicycle(reference, tmp_path / "single.toml")
    table = tomllib.loads(path.read_text())["bicycle"]
    assert not set(bk.DOUBLE_TRACK_KEYS) & set(table)
    assert bk.load_bicycle(path) == reference


def test_double_track_file_round_trip(tmp_path, double):
    path = bk.save_bicycle(double, tmp_path / "double.toml")
    assert set(bk.DOUBLE_TRACK_KEYS) <= set(tomllib.loads(path.read_text())["bicycle"])
    assert bk.load_bicycle(path) == double


def test_double_track_without_track_or_transfer_is_the_bicycle(reference):
    states, inputs = _random_points(40, seed=3)
    nearly = dataclasses.replace(reference, track=1e-12)  # takes the four-wheel code path
    np.testing.assert_allclose(bk.reduced_dynamics(states, inputs, nearly),
                               bk.reduced_dynamics(states, inputs, reference),
                               rtol=1e-9, atol=1e-9)


def test_double_track_backends_agree_and_mirror(double):
    states, inputs = _random_points(30, seed=4)
    f = bk.casadi_function(double)
    ref = bk.reduced_dynamics(states, inputs, double)
    for k in range(len(states)):
        np.testing.assert_allclose(np.asarray(f(states[k], inputs[k])).ravel(), ref[k],
                                   rtol=1e-9, atol=1e-9)
    mirrored = bk.reduced_dynamics(states * [-1, -1, 1], inputs * [-1, 1], double)
    np.testing.assert_allclose(mirrored, ref * [-1, -1, 1], rtol=1e-9, atol=1e-9)
    eq = bk.drift_equilibrium(double, -1.0, V=1.9)
    assert eq.exact and eq.r > 0


def test_load_transfer_moves_load_to_the_rear_when_the_car_accelerates(double):
    # Straight ahead, wheels spinning faster than the ground: the car accelerates forwards,
    # the front unloads, the rear loads: the rear pushes more than the front.
    still = dataclasses.replace(double, cg_height=0.0, B_rear=double.B, C_rear=double.C,
                                D_rear=double.D, E_rear=double.E)
    lifted = dataclasses.replace(still, cg_height=0.072)
    state, inputs = [0.0, 0.0, 1.0], [0.0, 40.0]
    ffx0, _, frx0, _ = bk.tyre_forces(state, inputs, still)
    ffx, _, frx, _ = bk.tyre_forces(state, inputs, lifted)
    assert frx0 > 0 and ffx0 > 0
    assert ffx < ffx0 and frx > frx0
    assert ffx + frx == pytest.approx(ffx0 + frx0, rel=0.05)


def test_inner_and_outer_wheels_make_a_yaw_moment_the_bicycle_lacks(reference):
    # A car yawing on a straight line with spinning wheels: the locked axle drives the inner
    # wheel harder than the outer one, a moment against the yaw rate that one wheel per axle
    # cannot have (its resultant passes through the axle centre).
    wide = dataclasses.replace(reference, track=0.24)
    state, inputs = np.array([2.0, 0.0, 1.5]), np.array([0.0, 60.0])
    assert bk.reduced_dynamics(state, inputs, wide)[0] < bk.reduced_dynamics(
        state, inputs, reference)[0] - 0.3


@pytest.mark.parametrize("key,value,match", [
    ("D_rear", -0.1, "D_rear"), ("track", -0.2, "track"), ("E_rear", 1.5, "E_rear"),
])
def test_bad_double_track_values_raise(reference, key, value, match):
    with pytest.raises(ParameterError, match=match):
        dataclasses.replace(reference, **{key: value}).validate("test")


def test_one_tyre_stays_one_tyre_when_it_is_changed(reference):
    # The rear tyre of a one-tyre model is the front's, not a copy taken at construction.
    weaker = dataclasses.replace(reference, D=0.8 * reference.D)
    assert weaker.rear_tyre == weaker.front_tyre and weaker.rear_tyre.D == 0.8 * reference.D
