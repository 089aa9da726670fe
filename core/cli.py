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


def _train(args: argparse.Namespace) -> int:
    from kukapick.agents.train_dqn import TrainSettings, train

    final = train(TrainSettings(
        out_dir=Path(args.out), policy=args.policy, n_envs=args.n_envs, seed=args.seed, timesteps=args.timesteps,
        resume=args.resume, hyperparams_file=Path(args.conf), overrides=tuple(args.hp),
        eval_every_steps=args.eval_every, eval_episodes=args.eval_episodes,
        checkpoint_every_steps=args.checkpoint_every, device=args.device, progress=not args.no_progress,
    ))
    print(f"model written to {final}")
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    from kukapick.agents.evaluate import evaluate, rows_to_csv
    from kukapick.io import write_bytes_atomic

    report, rows = evaluate(Path(args.model), episodes=args.episodes, perception=args.perception,
                            first_seed=args.seed, workers=args.workers,
                            video_dir=Path(args.video) if args.video else None, video_episodes=args.video_episodes)
    low, high = report["ci95"]
    classes = ", ".join(f"{name} {c['successes']}/{c['episodes']}" for name, c in report["per_class"].items())
    print(f"picked {report['successes']}/{report['episodes']} (95% CI {100 * low:.1f}-{100 * high:.1f}%; {classes}); "
          f"mean {report['mean_step_ms']:.2f} ms per step, {report['mean_episode_ms']:.0f} ms per episode")
    if args.json:
        write_json_atomic(Path(args.json), report)
    if args.csv:
        write_bytes_atomic(Path(args.csv), rows_to_csv(rows))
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

    from kukapick.agents.evaluate import EVAL_FIRST_SEED
    from kukapick.agents.train_dqn import DEFAULT_HYPERPARAMS

    train = groups.add_parser("train", help="train a DQN reacher on KukaPick-v0")
    train.add_argument("--out", required=True, metavar="RUN", help="run folder (model, config, checkpoints, plots)")
    train.add_argument("--policy", choices=("default", "seed"), default="default",
                       help="seed: the original 3 x 10 tanh net on the 3-d observation")
    train.add_argument("--n-envs", type=_positive_int, default=1, help="training envs (SubprocVecEnv when > 1)")
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--timesteps", type=_positive_int, default=None, help="default: n_timesteps of the YAML")
    train.add_argument("--resume", action="store_true", help="continue from RUN/checkpoints/last.zip")
    train.add_argument("--conf", default=str(DEFAULT_HYPERPARAMS), help="zoo-format hyperparameter YAML")
    train.add_argument("--hp", nargs="*", default=[], metavar="KEY=VALUE", help="override hyperparameters")
    train.add_argument("--eval-every", type=_positive_int, default=10_000, metavar="STEPS")
    train.add_argument("--eval-episodes", type=_positive_int, default=20)
    train.add_argument("--checkpoint-every", type=_positive_int, default=10_000, metavar="STEPS")
    train.add_argument("--device", default="auto", help="torch device (cpu, cuda, auto)")
    train.add_argument("--no-progress", action="store_true", help="no progress bar")
    train.set_defaults(func=_train)

    evaluate = groups.add_parser("evaluate", help="pick-success evaluation of a trained DQN")
    evaluate.add_argument("--model", required=True, metavar="PATH")
    evaluate.add_argument("--episodes", type=_positive_int, default=100)
    evaluate.add_argument("--perception", choices=("oracle",), default="oracle")
    evaluate.add_argument("--seed", type=int, default=EVAL_FIRST_SEED, help="seed of the first episode")
    evaluate.add_argument("--workers", type=_positive_int, default=1, help="parallel processes")
    evaluate.add_argument("--json", metavar="PATH", help="write the report as JSON")
    evaluate.add_argument("--csv", metavar="PATH", help="write one row per episode as CSV")
    evaluate.add_argument("--video", metavar="DIR", help="save the first episodes as GIFs (observer camera)")
    evaluate.add_argument("--video-episodes", type=_positive_int, default=3)
    evaluate.set_defaults(func=_evaluate)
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
