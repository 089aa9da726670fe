"""End-effector tracking error against the IK step, as in the seed's Figure 3.2.

    python benchmarks/ik_step_error.py [--png runs/bench/ik_step_error.png] [--json runs/bench/ik_step_error.json]

The TCP follows the same 0.36 m path (0.12 m forward, 0.12 m left, 0.12 m down) twice per step size:
- "IK per increment": the seed's scheme, the target advances one IK step per physics sub-step and IK is
  solved at every increment;
- "IK per action" (KukaPick-v0): IK solved once per 0.02 m action, joint targets interpolated over the
  sub-steps; only step sizes that divide 0.02 m apply.
Tracking error = distance from the TCP to its commanded target after each sub-step; the relative error
divides it by the step size. Also reported: ms of compute per metre travelled.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from kukapick.envs.robot import KukaArm
from kukapick.envs.sim import Simulation
from kukapick.io import save_figure_atomic, write_json_atomic
from kukapick.machine import cpu_and_cores

#: Each divides the path's 0.12 m legs, so the waypoints lie exactly one step apart.
IK_STEPS_M = (0.0005, 0.001, 0.002, 0.004, 0.005, 0.01, 0.02, 0.06)
ACTION_STEP_M = 0.02
START_M = np.array([0.55, 0.0, 0.1])
LEGS_M = (np.array([0.12, 0, 0]), np.array([0, 0.12, 0]), np.array([0, 0, -0.12]))


def waypoints(step_m: float) -> list[np.ndarray]:
    """Commanded targets every ``step_m`` along the path (legs end exactly on their corners)."""
    points, here = [], START_M.copy()
    for leg in LEGS_M:
        n = int(round(np.linalg.norm(leg) / step_m))
        if not np.isclose(n * step_m, np.linalg.norm(leg)):
            raise ValueError(f"an IK step of {step_m} m does not divide the {np.linalg.norm(leg)} m leg")
        points += [here + leg * (k / n) for k in range(1, n + 1)]
        here = here + leg
    return points


def track(arm: KukaArm, step_m: float, per_action: bool) -> tuple[float, float]:
    """Mean tracking error (m) and compute ms per metre along the path."""
    arm.reset_to(START_M)
    arm.sim.step(60)
    errors = []
    started = time.perf_counter()
    if per_action:
        n_substeps = int(round(ACTION_STEP_M / step_m))
        for target in waypoints(ACTION_STEP_M):
            start, goal = arm.commanded_joints_rad, arm.solve_ik(target)
            previous = arm.tcp_position() if not errors else previous_target
            for k in range(1, n_substeps + 1):
                arm._apply_motor_targets(start + (goal - start) * (k / n_substeps))
                arm.sim.step()
                commanded = previous + (target - previous) * (k / n_substeps)
                errors.append(np.linalg.norm(arm.tcp_position() - commanded))
            arm.commanded_joints_rad = goal
            previous_target = target
    else:
        for target in waypoints(step_m):
            arm.commanded_joints_rad = arm.solve_ik(target)
            arm._apply_motor_targets(arm.commanded_joints_rad)
            arm.sim.step()
            errors.append(np.linalg.norm(arm.tcp_position() - target))
    elapsed_ms = 1000 * (time.perf_counter() - started)
    path_m = sum(np.linalg.norm(leg) for leg in LEGS_M)
    return float(np.mean(errors)), elapsed_ms / path_m


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    # Outside docs/ by default: the committed figures change only when asked (then `kukapick report`).
    parser.add_argument("--png", default="runs/bench/ik_step_error.png")
    parser.add_argument("--json", default="runs/bench/ik_step_error.json")
    args = parser.parse_args()
    sim = Simulation()
    arm = KukaArm(sim)
    rows = []
    print(f"{'IK step m':>9s} {'scheme':>16s} {'mean err mm':>11s} {'err/step':>8s} {'ms per m':>8s}")
    for step_m in IK_STEPS_M:
        schemes = [("IK per increment", False)]
        if abs(ACTION_STEP_M / step_m - round(ACTION_STEP_M / step_m)) < 1e-9:
            schemes.append(("IK per action", True))
        for name, per_action in schemes:
            error_m, ms_per_m = track(arm, step_m, per_action)
            rows.append({"ik_step_m": step_m, "scheme": name, "mean_error_m": error_m,
                         "relative_error": error_m / step_m, "compute_ms_per_m": ms_per_m})
            print(f"{step_m:9.4f} {name:>16s} {1000 * error_m:11.2f} {error_m / step_m:8.2f} {ms_per_m:8.1f}")
    sim.close()
    for per_action in (r for r in rows if r["scheme"] == "IK per action"):  # against the per-increment peer
        peer = next(r for r in rows if r["scheme"] == "IK per increment" and r["ik_step_m"] == per_action["ik_step_m"])
        print(f"IK step {per_action['ik_step_m']:.4f} m, per action / per increment: error "
              f"{per_action['mean_error_m'] / peer['mean_error_m']:.2f}x, compute "
              f"{per_action['compute_ms_per_m'] / peer['compute_ms_per_m']:.2f}x")

    figure, (absolute, relative) = plt.subplots(1, 2, figsize=(10, 4))
    for name, marker in (("IK per increment", "o-"), ("IK per action", "s--")):
        chosen = [r for r in rows if r["scheme"] == name]
        steps = [r["ik_step_m"] for r in chosen]
        absolute.loglog(steps, [1000 * r["mean_error_m"] for r in chosen], marker, label=name)
        relative.semilogx(steps, [r["relative_error"] for r in chosen], marker, label=name)
    for axis, label in ((absolute, "mean tracking error (mm)"), (relative, "tracking error / IK step")):
        axis.axvline(0.001, color="grey", linestyle=":", label="default 0.001 m")
        axis.set_xlabel("IK step (m per physics sub-step)")
        axis.set_ylabel(label)
        axis.grid(True, which="both", alpha=0.3)
        axis.legend()
    figure.suptitle("Kuka iiwa TCP tracking error against IK step (benchmarks/ik_step_error.py)")
    figure.tight_layout()
    png = Path(args.png)
    save_figure_atomic(figure, png, dpi=110)
    write_json_atomic(Path(args.json), {"machine": cpu_and_cores(), "action_step_m": ACTION_STEP_M, "rows": rows})
    print(f"wrote {png} and {args.json}")


if __name__ == "__main__":
    main()
