"""The drift estimator's fast paths: the numba filter algebra against its numpy reference, and
the compiled CasADi model functions against the virtual machine (same results, a clean
fallback without a compiler)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from mjdrift.control import ekf_kernels, ekf_reference
from mjdrift.control import estimator as est_module
from mjdrift.design.bicycle import load_bicycle
from mjdrift.design.codegen import native
from mjdrift.params import load_params
from mjdrift.sensing import profile

N = est_module.N
TOL = 1e-12  # relative: the kernels make the reference's BLAS calls, so they agree exactly
# on one machine; across BLAS builds only to rounding


def close(a, b) -> bool:
    scale = max(1.0, float(np.abs(b).max()))
    return bool(np.abs(np.asarray(a) - np.asarray(b)).max() <= TOL * scale)


def random_states(seed: int, count: int):
    """Random filter states and covariances (SPD, variances over four decades)."""
    rng = np.random.default_rng(seed)
    for _ in range(count):
        L = rng.normal(size=(N, N)) * 10.0 ** rng.uniform(-4, 0, size=N)
        yield rng, rng.normal(size=N) * 3.0, L @ L.T


@pytest.fixture(scope="module")
def estimator():
    params = load_params()
    kf = est_module.ModelEstimator(params.estimation, 0.01, profile("mocap_imu"),
                                   load_bicycle(), est_module.Platform((0.01, 0.01),
                                                                      (0.02, 0.02)))
    kf.reset([0.0, 0.0, 0.0, 1.0, 0.0, 0.0])
    return kf


def test_the_prediction_kernel_agrees_with_the_reference(estimator):
    qi, qj = estimator._q_index[:2]
    for rng, X, P in random_states(0, 300):
        h = float(rng.choice([0.01, 0.005, 0.0031]))
        u = (0.3 * rng.normal(), 300.0 + 100.0 * rng.normal())
        buf = estimator._step_in
        buf[:N], buf[N:N + 2], buf[N + 2] = X, u, h
        estimator._step_eval()
        out, qv = estimator._step_out.copy(), estimator._q_values(h)
        for o in (out, np.where(np.arange(out.size) == 40, np.nan, out)):  # and the fallback
            Xk, Pk = ekf_kernels.predict(o, X, P, h, qi, qj, qv)
            Xr, Pr = ekf_reference.predict(o, X, P, h, qi, qj, qv)
            assert close(Xk, Xr) and close(Pk, Pr)


def test_the_update_kernels_agree_with_the_reference(estimator):
    R, r = estimator._R_pose, estimator._r_pose
    for rng, X, P in random_states(1, 300):
        innovation = rng.normal(size=3) * 0.01
        Xk, Pk = ekf_kernels.correct_pose(X, P, innovation, R, r)
        Xr, Pr = ekf_reference.correct_pose(X, P, innovation, R, r)
        assert close(Xk, Xr) and close(Pk, Pr)
        assert np.array_equal(Pk, Pk.T)
        i, e, var = int(rng.integers(N)), float(rng.normal()), float(rng.uniform(1e-6, 1.0))
        Xk, Pk = ekf_kernels.scalar_update(X, P, i, e, var)
        Xr, Pr = ekf_reference.scalar_update(X, P, i, e, var)
        # Element-wise only, no BLAS: the same operations in the same order, the same bits.
        assert np.array_equal(Xk, Xr) and np.array_equal(Pk, Pr)


def test_the_compiled_model_functions_give_the_virtual_machines_bits():
    if shutil.which("cc") is None:
        pytest.skip("no C compiler: the estimator runs the virtual machine")
    bicycle = load_bicycle()
    est_module._model_functions.cache_clear()
    try:
        compiled = est_module._model_functions(bicycle)
    finally:
        est_module._model_functions.cache_clear()
    vm = _vm_functions(bicycle)
    rng = np.random.default_rng(2)
    scale = np.array([3, 3, 4, 3, 3, 5, 1, 1, 3, 0.4, 400, 0.01, 0.1])
    for f_c, f_vm in zip(compiled, vm, strict=True):
        assert f_c.is_a("External"), "the compiled library did not load"
        n = f_vm.size1_in(0)
        for _ in range(200):
            x = rng.normal(size=n) * scale[:n]
            if n == N + 3:
                x[-1] = abs(x[-1]) * 0.01  # the step h, s
            assert np.array_equal(np.asarray(f_c(x)), np.asarray(f_vm(x)))


def _vm_functions(bicycle):
    """The estimator's model functions as CasADi builds them (no compilation)."""
    import mjdrift.design.codegen as codegen

    original = codegen.native
    codegen.native = lambda fn, cache_dir=None: fn
    est_module._model_functions.cache_clear()
    try:
        return est_module._model_functions(bicycle)
    finally:
        codegen.native = original
        est_module._model_functions.cache_clear()


def test_native_compiles_once_and_falls_back_without_a_compiler(tmp_path, monkeypatch):
    import casadi as ca

    x = ca.SX.sym("x", 2)
    fn = ca.Function("codegen_test", [x], [ca.vertcat(ca.sin(x[0]) * x[1], x[0] / x[1])])
    monkeypatch.setenv("CC", str(tmp_path / "no-such-compiler"))
    assert native(fn, tmp_path) is fn  # no compiler: the function itself
    if shutil.which("cc") is None:
        return
    monkeypatch.setenv("CC", "cc")
    compiled = native(fn, tmp_path)
    assert compiled.is_a("External")
    (library,) = tmp_path.glob("codegen_test-*.so")
    stamp = library.stat().st_mtime_ns
    assert native(fn, tmp_path).is_a("External") and library.stat().st_mtime_ns == stamp
    v = [0.7, -1.3]
    assert np.array_equal(np.asarray(compiled(v)), np.asarray(fn(v)))
    # A cached file that does not load (never this one: it is mapped into the process).
    import mjdrift.design.codegen as codegen

    broken = ca.Function("codegen_broken", [x], [2.0 * x])
    monkeypatch.setattr(codegen, "_compile",
                        lambda compiler, source, library: library.write_bytes(b"not a library"))
    assert native(broken, tmp_path) is broken


def test_the_estimator_without_a_compiler_gives_the_same_estimates(monkeypatch):
    params, bicycle = load_params(), load_bicycle()
    platform = est_module.Platform((0.01, 0.01), (0.02, 0.02))

    def run() -> np.ndarray:
        kf = est_module.ModelEstimator(params.estimation, 0.01, profile("mocap_imu"),
                                       bicycle, platform)
        kf.reset([0.0, 0.0, 0.0, 2.0, 0.0, 0.0], (0.0, 300.0))
        rng, out = np.random.default_rng(3), []
        for k in range(60):
            kf.send((0.3 * np.sin(0.1 * k), 300.0))
            t = (k + 1) * 0.01
            frame = None if k % 7 == 3 else (2.0 * t, 0.05 * t * t, 0.1 * t)
            imu = (0.0, 0.0, 0.1 + 0.01 * rng.normal(), 0.0, 0.0, 9.81)
            out.append(np.concatenate((kf.step(frame, 0.005, imu), kf.covariance.ravel())))
        return np.array(out)

    est_module._model_functions.cache_clear()
    try:
        compiled = run()
        est_module._model_functions.cache_clear()
        monkeypatch.setenv("CC", "/nonexistent/cc")
        fallback = run()
    finally:
        est_module._model_functions.cache_clear()
    assert np.array_equal(compiled, fallback)
