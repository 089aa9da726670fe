"""The ``kukapick`` command line: ``kukapick <group> <command> [options]``; ``--help`` on each."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from kukapick.io import write_json_atomic


def _positive_int(text: str) -> int:
    value = int(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return value


def _env_demo(args: argparse.Namespace) -> int:
    from kukapick.envs.demo import run_oracle_episodes

    summary = run_oracle_episodes(args.episodes, first_seed=args.seed, target=args.target, progress=True)
    print(f"scripted oracle picked {summary['successes']}/{summary['episodes']} "
          f"(duck {summary['per_class']['duck']['successes']}/{summary['per_class']['duck']['episodes']}, "
          f"ball {summary['per_class']['ball']['successes']}/{summary['per_class']['ball']['episodes']}); "
          f"mean {summary['mean_steps']:.1f} steps, {summary['mean_step_ms']:.2f} ms per step")
    if args.json:
        write_json_atomic(Path(args.json), summary)
    return 0


def _env_render(args: argparse.Namespace) -> int:
    from kukapick.envs.demo import save_camera_views

    for path in save_camera_views(Path(args.out), seed=args.seed):
        print(path)
    return 0


def _env_check(args: argparse.Namespace) -> int:
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env as gym_check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    for obs_mode in ("state", "seed", "rgbd"):
        env = gym.make("KukaPick-v0", obs_mode=obs_mode)
        gym_check_env(env.unwrapped, skip_render_check=True)
        sb3_check_env(env.unwrapped, warn=True)
        env.close()
        print(f"KukaPick-v0 obs_mode={obs_mode}: gymnasium and stable-baselines3 checks passed")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="kukapick", description=__doc__)
    groups = parser.add_subparsers(dest="group", required=True, metavar="GROUP")

    env = groups.add_parser("env", help="the KukaPick-v0 environment").add_subparsers(
        dest="command", required=True, metavar="COMMAND")
    demo = env.add_parser("demo", help="scripted oracle picks over seeded episodes; prints the success count")
    demo.add_argument("--episodes", type=_positive_int, default=20)
    demo.add_argument("--seed", type=int, default=0, help="seed of the first episode (then +1 each)")
    demo.add_argument("--target", choices=("duck", "ball"), default=None, help="fix the target (default: drawn)")
    demo.add_argument("--json", metavar="PATH", help="also write the summary as JSON")
    demo.set_defaults(func=_env_demo)
    render = env.add_parser("render", help="save the detector and observer camera views (RGB, depth, mask) as PNG")
    render.add_argument("--out", required=True, metavar="DIR")
    render.add_argument("--seed", type=int, default=0)
    render.set_defaults(func=_env_render)
    check = env.add_parser("check", help="run the gymnasium and stable-baselines3 environment checkers")
    check.set_defaults(func=_env_check)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, FileNotFoundError, FileExistsError) as error:
        print(f"kukapick: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
