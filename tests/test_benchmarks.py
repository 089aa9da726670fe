"""The benchmark scripts' geometry (their timings are not tested: they are printed against peers)."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def _script(name: str):
    spec = importlib.util.spec_from_file_location(name, BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_ik_benchmark_s_waypoints_lie_one_ik_step_apart():
    ik = _script("ik_step_error")
    for step_m in ik.IK_STEPS_M:
        path = np.array([ik.START_M, *ik.waypoints(step_m)])
        assert np.allclose(np.linalg.norm(np.diff(path, axis=0), axis=1), step_m), step_m
    with pytest.raises(ValueError, match="0.05 m does not divide"):
        ik.waypoints(0.05)


def test_the_tracking_benchmark_s_converged_solver_tracks_closer_and_is_put_back():
    import gymnasium as gym

    from kukapick.envs.robot import KukaArm

    tracking = _script("tcp_tracking")
    shipped_solver = KukaArm.solve_ik
    env = gym.make("KukaPick-v0")
    try:
        shipped = tracking.forward_run(env)
        with tracking.converged_ik():
            converged = tracking.forward_run(env)
    finally:
        env.close()
    assert KukaArm.solve_ik is shipped_solver
    assert len(shipped) == len(converged) == 12
    assert max(converged[:6]) < 1.0 < shipped[5]  # the env's single solve falls behind; converged holds under 1 mm
