"""The MuJoCo platform: model structure, parameters applied, actuator lag/delay, locked
differential, state conventions, determinism, and loud failure on bad input or instability."""

import dataclasses
import math
import xml.etree.ElementTree as ET

import mujoco
import numpy as np
import pytest

from mjdrift.sim.physics import (
    CAR_FILE,
    SCENE_FILE,
    Perturbation,
    SimulationError,
    build_model,
    clear_platform_cache,
    settled_platform,
)
from mjdrift.sim.simulator import Simulator


def test_scene_structure(sim):
    m = sim.model
    assert m.body("chassis").id > 0
    assert m.jnt_type[m.body_jntadr[m.body("chassis").id]] == mujoco.mjtJoint.mjJNT_FREE
    hinge_wheels = [
        m.joint(j).name for j in range(m.njnt)
        if "wheel" in m.joint(j).name and m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE
    ]
    assert len(hinge_wheels) == 4
    assert m.nu == 2
    assert {m.actuator(i).name for i in range(m.nu)} == {"steering", "drive"}
    cams = {m.camera(i).name for i in range(m.ncam)}
    assert {"track", "top"} <= cams


def test_realistic_size(sim):
    m = sim.model
    mass = m.body_subtreemass[m.body("chassis").id]
    assert 2.0 <= mass <= 5.0
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    front = d.xpos[m.body("wheel_front_left").id]
    rear = d.xpos[m.body("wheel_rear_left").id]
    assert 0.26 <= front[0] - rear[0] <= 0.32
    assert sim.wheel_radius == pytest.approx(0.05, abs=0.005)


def test_xml_nominal_values_match_parameter_file(params):
    """The XML is loadable on its own; its nominal values must not drift from params.toml."""
    root = ET.parse(CAR_FILE).getroot()
    acts = {a.get("name"): a for a in root.iter("general")}
    st, dr = params.steering, params.drive
    assert float(acts["steering"].get("dynprm")) == st.time_constant
    assert float(acts["steering"].get("delay")) == st.delay
    assert [float(v) for v in acts["steering"].get("ctrlrange").split()] == [
        -st.max_angle, st.max_angle]
    assert float(acts["drive"].get("dynprm")) == dr.time_constant
    assert float(acts["drive"].get("delay")) == dr.delay
    assert [float(v) for v in acts["drive"].get("ctrlrange").split()] == [0.0, dr.omega_max]
    tyre = next(d for d in root.iter("default") if d.get("class") == "tyre").find("geom")
    assert float(tyre.get("friction").split()[0]) == params.tyre.friction
    opt = root.find("option")
    assert float(opt.get("timestep")) == params.sim.physics_dt


def test_perturbations_go_through_model_editing(params):
    m = build_model(params, Perturbation(friction_scale=0.8, delay=0.04))
    tyre = m.geom("tyre_rear_left")
    assert tyre.friction[0] == pytest.approx(0.8 * params.tyre.friction)
    assert m.actuator_delay[m.actuator("drive").id] == pytest.approx(0.04)
    assert m.actuator_delay[m.actuator("steering").id] == pytest.approx(0.04)
    nominal = build_model(params)
    assert nominal.geom("tyre_rear_left").friction[0] == pytest.approx(params.tyre.friction)


def _response_onset(model, act_name, step_value, substeps=200):
    """Time (s) from a command step until the actuator's filter state starts to move."""
    d = mujoco.MjData(model)
    mujoco.mj_forward(model, d)
    act = model.actuator(act_name)
    adr = model.actuator_actadr[act.id]
    mujoco.mj_step(model, d, nstep=20)
    t_step = d.time
    d.ctrl[act.id] = step_value
    for _ in range(substeps):
        mujoco.mj_step(model, d)
        if abs(d.act[adr]) > 1e-9:
            return d.time - t_step
    return math.inf


@pytest.mark.parametrize("delay", [None, 0.04])
def test_actuator_delay_is_the_configured_one(params, delay):
    model = build_model(params, Perturbation(delay=delay))
    dt = params.sim.physics_dt
    for name, value, nominal in (
        ("steering", 0.3, params.steering.delay),
        ("drive", 100.0, params.drive.delay),
    ):
        expected = nominal if delay is None else delay
        onset = _response_onset(model, name, value)
        # The filter moves on the first step whose delayed read sees the new command.
        assert onset == pytest.approx(expected + dt, abs=1.01 * dt), name


def test_actuator_first_order_lag(params):
    """After the delay, the filter state reaches 63 % of a step after one time constant."""
    model = build_model(params, Perturbation(delay=0.0))
    d = mujoco.MjData(model)
    mujoco.mj_forward(model, d)
    act = model.actuator("drive")
    adr = model.actuator_actadr[act.id]
    d.ctrl[act.id] = 100.0
    mujoco.mj_step(model, d, nstep=int(round(params.drive.time_constant / params.sim.physics_dt)))
    assert d.act[adr] == pytest.approx(100.0 * (1 - math.exp(-1)), rel=0.03)


def test_reset_places_com_state(sim):
    state = sim.reset((5.0, -3.0, 2.0), (1.0, -1.5, 1.9), wheel_speed=90.0, command=(0.1, 90.0))
    assert state == pytest.approx([5.0, -3.0, 2.0, 1.0, -1.5, 1.9], abs=1e-3)
    assert sim.physics.wheel_speeds() == pytest.approx([90.0] * 4, rel=1e-6)
    assert sim.command == pytest.approx([0.1, 90.0])


def test_reduced_state_convention(sim):
    """Counter-clockwise drift: heading 1 rad left of the velocity gives beta = -1, r > 0."""
    psi = math.pi / 2 + 1.0  # heading 1 rad left of the velocity direction (+y)
    sim.reset((1.0, 0.0, psi), (0.0, 1.9, 1.9), wheel_speed=90.0)
    r, beta, v = sim.reduced_state()
    assert r == pytest.approx(1.9, abs=1e-6)
    assert beta == pytest.approx(-1.0, abs=1e-6)
    assert v == pytest.approx(1.9, abs=1e-6)


def _drift(sim, steps, omega=100.0):
    """Hold a counter-clockwise drift with a plain sideslip loop; return wheel speed spreads."""
    psi = math.pi / 2 + 1.0
    sim.reset((1.0, 0.0, psi), (0.0, 1.9, 1.9), wheel_speed=omega, command=(0.1, omega))
    spreads, integral = [], 0.0
    for _ in range(steps):
        _, beta, _ = sim.reduced_state()
        e = beta + 1.0
        integral += e * sim.control_dt
        sim.step(0.1 + e + integral, omega)
        w = sim.physics.wheel_speeds()
        spreads.append((w.max() - w.min()) / abs(w.mean()))
    return np.array(spreads)


def test_locked_differential_in_a_drift(sim):
    spreads = _drift(sim, 300)
    assert spreads.max() < 0.02
    _, beta, _ = sim.reduced_state()
    assert beta == pytest.approx(-1.0, abs=0.1)  # the plain loop really drifts


def test_aggressive_random_driving_is_stable(params):
    """A minute of random full-range commands: no NaN, no warning, wheels stay locked."""
    sim = Simulator(params, seed=3)
    rng = np.random.default_rng(3)
    spreads = []
    for k in range(6000):
        if k % 50 == 0:
            delta, omega = rng.uniform(-0.45, 0.45), rng.uniform(0.0, 200.0)
        sim.step(delta, omega)  # raises SimulationError on NaN / warning / roll-over
        w = sim.physics.wheel_speeds()
        if abs(w.mean()) > 20:
            spreads.append((w.max() - w.min()) / abs(w.mean()))
    assert np.all(np.isfinite(sim.full_state()))
    assert np.percentile(spreads, 99) < 0.02
    assert max(spreads) < 0.05  # only at full-range command steps


def test_deterministic_for_a_seed(params):
    def run(seed):
        sim = Simulator(params, noise=True, seed=seed)
        sim.reset((0.0, 0.0, 0.0), (1.0, 0.0, 0.0))
        out = [sim.step(0.2, 60.0).measured for _ in range(100)]
        return np.array(out), sim.full_state()

    a, sa = run(7)
    b, sb = run(7)
    c, _ = run(8)
    assert np.array_equal(a, b) and np.array_equal(sa, sb)
    assert not np.array_equal(a, c)


def test_noise_feeds_a_kalman_estimate(params):
    sim = Simulator(params, noise=True, seed=1)
    sim.reset((0.0, 0.0, 0.0), (1.5, 0.0, 0.0))
    errors = []
    for _ in range(200):
        res = sim.step(0.0, 30.0)
        errors.append(res.measured - res.state)
    errors = np.array(errors)[50:]
    assert np.abs(errors).max() > 0  # the controller really sees an estimate
    assert np.sqrt(np.mean(errors[:, 3] ** 2)) < 0.2  # m/s, velocity estimate


@pytest.mark.parametrize("command", [(math.nan, 10.0), (0.0, math.inf)])
def test_non_finite_command_is_refused(sim, command):
    sim.reset()
    with pytest.raises(ValueError, match="finite"):
        sim.step(*command)


def test_commands_saturate_at_the_limits(sim, params):
    sim.reset()
    sim.step(2.0, 1e4)
    assert sim.command == pytest.approx([params.steering.max_angle, params.drive.omega_max])


def test_instability_raises_a_clear_error(sim):
    sim.reset()
    sim.data.qvel[:] = 1e12  # a blow-up, as a diverging integrator would produce
    with pytest.raises(SimulationError) as info:
        sim.step(0.0, 0.0)
    assert "t = " in str(info.value)
    assert info.value.kind in {"warning", "nan", "blowup", "rollover"}


def test_bad_perturbations_are_refused():
    with pytest.raises(ValueError, match="friction"):
        Perturbation(friction_scale=0.0)
    with pytest.raises(ValueError, match="delay"):
        Perturbation(delay=-0.01)


def test_scene_includes_the_car():
    root = ET.parse(SCENE_FILE).getroot()
    assert root.find("include").get("file") == "rc_car.xml"


def test_reset_prefills_filters_and_delay_buffers(params):
    """Starting in steady motion: the delayed, filtered command is the reset command at once."""
    sim = Simulator(params, Perturbation(delay=0.04))
    sim.reset((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), wheel_speed=90.0, command=(0.2, 90.0))
    model, data = sim.model, sim.data
    acts = [model.actuator_actadr[model.actuator(n).id] for n in ("steering", "drive")]
    for _ in range(10):
        mujoco.mj_step(model, data)
        assert data.act[acts] == pytest.approx([0.2, 90.0], rel=1e-9)


def test_advance_is_step_without_the_result(params):
    a, b = Simulator(params), Simulator(params)
    for s in (a, b):
        s.reset((0.0, 0.0, 0.3), (1.0, 0.2, 0.0))
    for k in range(30):
        command = (0.3 * math.sin(k / 5), 40.0 + k)
        result = a.step(*command)
        state = b.advance(*command)
        assert np.array_equal(result.state, state) and result.measured is a.measured
        assert np.array_equal(a.command, b.command)
    assert np.array_equal(state, b.full_state())


@pytest.mark.parametrize(("factor", "kind"), [(0.9, None), (1.5, "blowup")])
def test_speed_check(params, factor, kind):
    sim = Simulator(params)
    sim.reset()
    sim.data.qpos[2] += 0.3  # in the air: nothing slows the chassis within a step
    sim.data.qvel[0] = factor * params.checks.max_speed
    if kind is None:
        sim.step(0.0, 0.0)
        return
    with pytest.raises(SimulationError) as info:
        sim.step(0.0, 0.0)
    assert info.value.kind == kind


@pytest.mark.parametrize(("factor", "kind"), [(0.9, None), (1.3, "rollover")])
def test_tilt_check(params, factor, kind):
    sim = Simulator(params)
    sim.reset()
    roll = factor * params.checks.max_tilt
    data = sim.data
    data.qpos[2] += 0.5
    data.qpos[3:7] = [math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0]
    mujoco.mj_forward(sim.model, data)
    if kind is None:
        sim.step(0.0, 0.0)
        assert sim.physics.tilt() == pytest.approx(roll, abs=0.05)
        return
    with pytest.raises(SimulationError) as info:
        sim.step(0.0, 0.0)
    assert info.value.kind == kind


def test_platform_is_built_once_per_process_and_copied(params):
    def tyre_friction(s):
        return s.model.geom("tyre_front_left").friction[0]

    clear_platform_cache()
    fresh = Simulator(params)  # compiled and settled
    cached = Simulator(params)
    assert cached.model is not fresh.model  # a copy: changing one cannot change the other
    for name in ("geom_friction", "actuator_gainprm", "actuator_dynprm", "body_mass"):
        assert np.array_equal(getattr(cached.model, name), getattr(fresh.model, name))
    assert np.array_equal(cached.physics.rest_qpos, fresh.physics.rest_qpos)
    assert cached.physics.com_offset == fresh.physics.com_offset
    cached.model.geom_friction[:] = 0.0
    assert tyre_friction(Simulator(params)) == tyre_friction(fresh) > 0
    # The same steps from the same start, compiled or cached.
    cached = Simulator(params)
    for s in (fresh, cached):
        s.reset((0.0, 0.0, 0.0), (1.0, 0.0, 0.0))
    for _ in range(20):
        assert np.array_equal(fresh.advance(0.2, 50.0), cached.advance(0.2, 50.0))
    # Another platform is another model.
    slippery = Simulator(params, Perturbation(friction_scale=0.5))
    assert tyre_friction(slippery) == pytest.approx(0.5 * tyre_friction(fresh))


def test_parameters_that_cannot_key_the_cache_still_build(params):
    odd = dataclasses.replace(params, source=["not", "hashable"])
    model, rest_qpos, com_offset = settled_platform(odd, Perturbation(), SCENE_FILE)
    reference, reference_qpos, reference_offset = settled_platform(params, Perturbation(),
                                                                   SCENE_FILE)
    assert np.array_equal(rest_qpos, reference_qpos) and com_offset == reference_offset
    assert np.array_equal(model.geom_friction, reference.geom_friction)
