"""Simulator.snapshot / restore (mjdrift.sim.simulator): a run from a restored snapshot gives
the same bits as the run that reached it, as calibration's rollouts rely on."""

import numpy as np
import pytest

from mjdrift.sim.simulator import SimulationError, Simulator

START = ((0.3, -0.2, 0.4), (1.5, 0.4, 0.5))  # pose (m, m, rad), world velocity


def _commands(n: int, seed: int) -> list[tuple[float, float]]:
    """Full-range (delta rad, omega rad/s) changing every 0.25 s: a drifting, sliding run
    (the actuator lag filters, delay buffers and the contact solver's warm start all
    matter)."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        out += [(rng.uniform(-0.45, 0.45), rng.uniform(0.0, 200.0))] * 25
    return out[:n]


def _run(sim: Simulator, commands) -> np.ndarray:
    """Per step: the true and measured state, the command held and the time."""
    rows = []
    for delta, omega in commands:
        result = sim.step(delta, omega)
        rows.append([*result.state, *result.measured, *sim.command, sim.time])
    return np.array(rows)


def _mjdata(sim: Simulator) -> dict[str, np.ndarray]:
    d = sim.data
    return {name: np.array(getattr(d, name)) for name in
            ("qpos", "qvel", "act", "ctrl", "history", "qacc_warmstart", "time", "qacc")}


def test_a_restored_snapshot_runs_the_same_bits_as_the_run_from_the_reset(params):
    commands = _commands(300, seed=4)
    whole = Simulator(params)
    whole.reset(*START)
    expected = _run(whole, commands)
    sim = Simulator(params)
    sim.reset(*START)
    _run(sim, commands[:120])
    snap = sim.snapshot()
    assert np.array_equal(_run(sim, commands[120:]), expected[120:])
    for _ in range(2):  # the snapshot survives a restore: every rollout starts from it
        state = sim.restore(snap)
        assert np.array_equal(state, expected[119, :6])
        assert np.array_equal(_run(sim, commands[120:]), expected[120:])
    # All of mjData, not only the state: the warm start and the delay buffers too.
    sim.restore(snap)
    again = Simulator(params)
    again.reset(*START)
    _run(again, commands[:120])
    for name, value in _mjdata(again).items():
        assert np.array_equal(_mjdata(sim)[name], value), name


def test_a_snapshot_restores_after_a_failed_episode_and_after_a_reset(params):
    commands = _commands(200, seed=5)
    sim = Simulator(params)
    sim.reset(*START)
    _run(sim, commands[:50])
    snap = sim.snapshot()
    expected = _run(sim, commands[50:])
    sim.data.qvel[0] = 10 * params.checks.max_speed  # a blow-up ends the episode
    with pytest.raises(SimulationError):
        sim.step(0.0, 0.0)
    assert sim.task.error is not None
    sim.restore(snap)
    assert sim.task.error is None and sim.task.failure is None
    assert np.array_equal(_run(sim, commands[50:]), expected)
    # A reset in between makes new views of mjData: the snapshot's own still work.
    sim.reset()
    sim.step(0.1, 20.0)
    sim.restore(snap)
    assert np.array_equal(_run(sim, commands[50:]), expected)


def test_a_snapshot_is_not_another_simulators_nor_under_noise(params):
    sim = Simulator(params)
    sim.reset(*START)
    snap = sim.snapshot()
    with pytest.raises(ValueError, match="only the simulator it was taken from"):
        Simulator(params).restore(snap)
    noisy = Simulator(params, noise=True, seed=2)
    with pytest.raises(ValueError, match="pose noise"):
        noisy.snapshot()
