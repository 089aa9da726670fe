"""How far the TCP ends from its commanded target after an action, as the env moves it, against the
same motion with PyBullet's IK solver run to convergence.

    python benchmarks/tcp_tracking.py [--episodes 40] [--json runs/bench/tcp_tracking.json]

The env solves IK once per action with PyBullet's default iterations (``KukaArm.solve_ik``), and that
solution is not converged: along a straight run the TCP falls further behind the target each step.
Three measurements, each with the env's solver and with ``maxNumIterations=100, residualThreshold=1e-6``:

- *forward run*: ``reset(seed=0)``, then twelve "forward" (+x) actions; the error after each (mm);
- *random policy*: uniformly random actions (a grasping "down" replaced by "stop") over ``--episodes``
  seeded episodes; the error's median, 95th percentile and maximum after each action (mm);
- *reach*: the commanded TCP walked to a point in 2 cm moves and left to settle for 60 sub-steps; the
  settled error (mm) at the workspace's far x edge and 4 cm inside it.
"""

from __future__ import annotations

import argparse
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import gymnasium as gym
import numpy as np
import pybullet as p

import kukapick  # noqa: F401  (registers KukaPick-v0)
from kukapick.envs.kuka_pick_env import ACTION_NAMES, DOWN_ACTION
from kukapick.envs.robot import ARM_LINK, KukaArm
from kukapick.io import write_json_atomic

FORWARD_ACTION = ACTION_NAMES.index("forward")
STOP_ACTION = ACTION_NAMES.index("stop")
#: Points relative to the tray floor (x, y world; z above the floor), metres: on and inside the far x edge.
REACH_POINTS_M = ((0.82, 0.075, 0.05), (0.82, 0.30, 0.05), (0.82, 0.075, 0.28), (0.78, 0.075, 0.05), (0.78, 0.30, 0.05))


@contextmanager
def converged_ik() -> Iterator[None]:
    """``KukaArm.solve_ik`` with the solver iterated to convergence, for the duration of the block."""
    shipped = KukaArm.solve_ik

    def solve_ik(arm: KukaArm, tcp_target_m: np.ndarray) -> np.ndarray:
        flange_target = np.asarray(tcp_target_m, dtype=float) - arm._tcp_from_flange_down_m
        solution = p.calculateInverseKinematics(arm.body_id, ARM_LINK, flange_target.tolist(), arm.down_orientation,
                                                maxNumIterations=100, residualThreshold=1e-6,
                                                physicsClientId=arm.sim.client_id)
        return np.clip(np.array(solution[:7]), arm.joint_lower_rad, arm.joint_upper_rad)

    KukaArm.solve_ik = solve_ik
    try:
        yield
    finally:
        KukaArm.solve_ik = shipped


def error_mm(env: gym.Env) -> float:
    base = env.unwrapped
    return 1000.0 * float(np.linalg.norm(base.arm.tcp_position() - base._commanded_tcp))


def forward_run(env: gym.Env) -> list[float]:
    env.reset(seed=0)
    errors = []
    for _ in range(12):
        env.step(FORWARD_ACTION)
        errors.append(round(error_mm(env), 2))
    return errors


def random_policy(env: gym.Env, episodes: int) -> dict[str, float]:
    rng = np.random.default_rng(0)
    errors = []
    for episode in range(episodes):
        env.reset(seed=episode)
        done = False
        while not done:
            action = int(rng.integers(len(ACTION_NAMES)))
            if action == DOWN_ACTION and env.unwrapped.starts_grasp(action):
                action = STOP_ACTION  # keep the episode going: a grasp ends it
            _, _, terminated, truncated, _ = env.step(action)
            errors.append(error_mm(env))
            done = terminated or truncated
    median, p95, worst = np.percentile(errors, [50, 95, 100])
    return {"actions": len(errors), "median_mm": round(median, 2), "p95_mm": round(p95, 2), "max_mm": round(worst, 2)}


def settled_reach(env: gym.Env, point_m: tuple[float, float, float]) -> float:
    base = env.unwrapped
    env.reset(seed=0)
    goal = np.array(point_m) + base._floor
    commanded = base._commanded_tcp.copy()
    for _ in range(60):
        commanded = commanded + np.clip(goal - commanded, -base.action_step_m, base.action_step_m)
        base.arm.move_tcp(commanded, base.n_substeps)
    base.sim.step(60)
    return round(1000.0 * float(np.linalg.norm(base.arm.tcp_position() - goal)), 1)


def measure(episodes: int) -> dict:
    env = gym.make("KukaPick-v0")
    try:
        return {"forward_run_mm": forward_run(env), "random_policy": random_policy(env, episodes),
                "reach_mm": {str(point): settled_reach(env, point) for point in REACH_POINTS_M}}
    finally:
        env.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=40)
    parser.add_argument("--json", default="runs/bench/tcp_tracking.json")
    args = parser.parse_args()
    shipped = measure(args.episodes)
    with converged_ik():
        converged = measure(args.episodes)
    for name, result in (("env (one default IK solve per action)", shipped), ("IK iterated to convergence", converged)):
        policy = result["random_policy"]
        print(f"{name}:\n  forward x12 (mm): {result['forward_run_mm']}\n"
              f"  random policy, {policy['actions']} actions (mm): median {policy['median_mm']}, "
              f"p95 {policy['p95_mm']}, max {policy['max_mm']}")
        for point, error in result["reach_mm"].items():
            print(f"  settled at {point} m above the tray floor: {error} mm off")
    ratio = shipped["random_policy"]["median_mm"] / converged["random_policy"]["median_mm"]
    print(f"median error after an action: env {ratio:.2f}x the converged solver's")
    write_json_atomic(Path(args.json), {"episodes": args.episodes, "env": shipped, "converged_ik": converged})


if __name__ == "__main__":
    main()
