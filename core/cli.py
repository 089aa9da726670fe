"""The kukapick command line: kukapick GROUP COMMAND [options]; --help on each."""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import re
import signal
import sys
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

from kukapick.io import write_json_atomic


def _number(text: str, convert: Callable[[str], Any], accepted: Callable[[Any], bool], expected: str) -> Any:
    """``text`` converted, if it converts to a value ``accepted`` takes; argparse prints the message
    ("must be ``expected``") with the option's name."""
    try:
        value = convert(text)
    except ValueError:
        value = None
    if value is None or not accepted(value):
        raise argparse.ArgumentTypeError(f"must be {expected}, got {text}")
    return value


def _positive_int(text: str) -> int:
    return _number(text, int, lambda value: value >= 1, "a positive integer")


def _seed(text: str) -> int:
    # gymnasium and numpy take no negative seed, numpy's legacy generator (SB3 seeds it) none of 2**32 or more,
    # and the commands add offsets to it (the evaluation env's, a fold's)
    return _number(text, int, lambda value: 0 <= value < 2**31, "a non-negative integer below 2**31")


def _positive_float(text: str) -> float:
    return _number(text, float, lambda value: math.isfinite(value) and value > 0, "a positive, finite number")


def _fraction(text: str) -> float:
    return _number(text, float, lambda value: 0.0 <= value <= 1.0, "a fraction from 0 to 1")  # NaN fails both


def _score(text: str) -> float:
    return _number(text, float, lambda value: 0.0 <= value <= 1.0, "a detection score from 0 to 1")


def _device(text: str) -> str:
    """A torch device name as the commands take it, and for ``cuda`` a GPU that is there: checked here,
    where a typo or a missing driver would otherwise fail deep inside torch with its traceback."""
    match = re.fullmatch(r"cpu|cuda(?::(\d+))?", text)
    if not match:
        raise argparse.ArgumentTypeError(f"must be cpu, cuda or cuda:N, got {text!r}")
    if text != "cpu":
        import torch  # only when a GPU is named: torch takes a second or two to import

        gpus = torch.cuda.device_count() if torch.cuda.is_available() else 0
        index = int(match.group(1) or 0)
        if index >= gpus:
            raise argparse.ArgumentTypeError(
                f"{text}: torch finds {gpus} GPU(s) here, cuda:0 to cuda:{gpus - 1}" if gpus
                else f"{text}: torch finds no GPU on this machine (give --device cpu)")
    return text


def _device_or_auto(text: str) -> str:
    """:func:`_device`, or ``auto`` (SB3's choice: a GPU where there is one)."""
    return text if text == "auto" else _device(text)


def _output(text: str, folder: bool) -> str:
    """An output path checked before any work: an existing file where a folder must be (the path itself
    for an output folder, or a parent) would otherwise fail only when the long job writes its result."""
    path = Path(text)
    try:
        ancestor = next((parent for parent in path.parents if parent.exists()), None)
        if ancestor is not None and not ancestor.is_dir():
            raise argparse.ArgumentTypeError(f"{ancestor} is a file, not a folder")
        if folder and path.exists() and not path.is_dir():
            raise argparse.ArgumentTypeError(f"{path} is a file, not a folder")
        if not folder and path.is_dir():
            raise argparse.ArgumentTypeError(f"{path} is a folder, not a file")
    except PermissionError as error:  # a folder on the way that this user may not search
        raise argparse.ArgumentTypeError(f"cannot look at {path}: {error}") from error
    return text


def _output_file(text: str) -> str:
    return _output(text, folder=False)


def _output_dir(text: str) -> str:
    return _output(text, folder=True)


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
    from kukapick.agents.train_dqn import TrainingInterrupted, TrainSettings, train

    try:
        final = train(TrainSettings(
            out_dir=Path(args.out), policy=args.policy, n_envs=args.n_envs, seed=args.seed, timesteps=args.timesteps,
            resume=args.resume, hyperparams_file=Path(args.conf), overrides=tuple(args.hp),
            eval_every_steps=args.eval_every, eval_episodes=args.eval_episodes,
            checkpoint_every_steps=args.checkpoint_every, device=args.device, progress=not args.no_progress,
        ))
    except TrainingInterrupted as stopped:
        print(f"model written to {stopped.model_path} at step {stopped.steps}; --resume goes on")
        raise  # main() exits 130, as every interrupted command does
    print(f"model written to {final}")
    return 0


def _perception_options(args: argparse.Namespace) -> dict | None:
    """The detector perception's options the user gave (the rest take VisionPerception's defaults), or
    None for the oracle, which refuses them: it reads the simulator and would ignore them."""
    given = {key: value for key, value in (("detector", args.detector), ("mapping", args.mapping),
                                           ("redetect_every", args.redetect_every)) if value}
    if args.perception == "detector":
        for key in ("detector", "mapping"):
            if key in given and not Path(given[key]).exists():  # a run folder, or the detector's model.pth
                raise FileNotFoundError(f"--{key} {given[key]}: no such run folder or file")
        return given
    if given:
        flags = ["--" + key.replace("_", "-") for key in given]
        listed = ", ".join(flags[:-1]) + " and " + flags[-1] if len(flags) > 1 else flags[0]
        raise ValueError(f"{listed} {'takes' if len(flags) == 1 else 'take'} effect only with"
                         " --perception detector: the oracle reads the simulator")
    return None


def _evaluate(args: argparse.Namespace) -> int:
    from kukapick.agents.evaluate import VIDEO_EPISODES, evaluate, rows_to_csv
    from kukapick.io import write_bytes_atomic

    if args.video_episodes and not args.video:
        raise ValueError("--video-episodes takes effect only with --video DIR")
    report, rows = evaluate(Path(args.model), episodes=args.episodes, perception=args.perception,
                            first_seed=args.seed, workers=args.workers,
                            video_dir=Path(args.video) if args.video else None,
                            video_episodes=args.video_episodes or VIDEO_EPISODES,
                            perception_options=_perception_options(args), progress=True)
    low, high = report["ci95"]
    classes = ", ".join(f"{name} {c['successes']}/{c['episodes']}" for name, c in report["per_class"].items())
    failures = ", ".join(f"{cause} {count}" for cause, count in report["failures"].items() if count)
    print(f"picked {report['successes']}/{report['episodes']} (95% CI {100 * low:.1f}-{100 * high:.1f}%; {classes}); "
          + (f"failures: {failures}; " if failures else "")
          + f"mean {report['mean_step_ms']:.2f} ms per step, {report['mean_episode_ms']:.0f} ms per episode")
    for path, write in ((args.json, lambda target: write_json_atomic(target, report)),
                        (args.csv, lambda target: write_bytes_atomic(target, rows_to_csv(rows)))):
        if path:
            if Path(path).exists():  # a report is meant to be written again, but not unnoticed
                print(f"replacing {path}")
            write(Path(path))
    return 0


def _detector_dataset(args: argparse.Namespace) -> int:
    from kukapick.detection.dataset import render_dataset

    summary = render_dataset(Path(args.out), args.images, seed=args.seed, distractors=not args.no_distractors,
                             split_fractions=tuple(args.split))
    print(f"wrote {summary['images']} images {summary['splits']} to {args.out}; objects {summary['objects_per_class']}")
    return 0


def _detector_check(args: argparse.Namespace) -> int:
    from kukapick.detection.dataset import check_dataset

    report = check_dataset(Path(args.data), args.classes, Path(args.annotations) if args.annotations else None)
    print(f"{report['images']} good images; objects per class {report['objects_per_class']}; "
          f"{report['images_without_objects']} without objects")
    for name, stats in report["box_side_px"].items():
        print(f"  {name}: box side {stats['min']:.0f}-{stats['max']:.0f} px (median {stats['median']:.0f})")
    shown = 5  # of each list below: the JSON report holds them all
    for found in report["images_not_as_named"][:shown]:
        print(f"  {found['file']}: <filename> {found['filename']!r} not found, used {found['image']}")
    if len(report["images_not_as_named"]) > shown:
        print(f"  ... and {len(report['images_not_as_named']) - shown} more XML files whose image is not the one "
              f"<filename> names (see --json)")
    if unannotated := report["images_without_xml"]:
        print(f"{len(unannotated)} image(s) without XML, left out: {', '.join(unannotated[:shown])}"
              + (", ..." if len(unannotated) > shown else ""))
    for group in report["classes_differing_in_case"]:
        print(f"WARNING: classes {', '.join(map(repr, group))} differ only in case: a typo? each would train as a "
              "class of its own; fix the XML (with --classes, the one not named is refused as unknown)")
    for bad in report["bad_files"]:
        print(f"BAD {bad['reason']}")
    if args.json:
        write_json_atomic(Path(args.json), report)
    return 1 if report["bad_files"] else 0


def _detector_train(args: argparse.Namespace) -> int:
    from kukapick.detection.presets import PRESETS
    from kukapick.detection.train import DetectorTrainSettings, train_detector

    chosen = {**PRESETS[args.preset], **{k: v for k, v in vars(args).items() if k in PRESETS[args.preset]
                                         and v is not None}}
    if args.resume:  # a resumed run keeps its own epochs, batch size and rate, not the preset's, unless given
        for name in ("epochs", "batch_size", "learning_rate"):
            if getattr(args, name) is None:
                del chosen[name]
    summary = train_detector(DetectorTrainSettings(
        data_dir=Path(args.data), out_dir=Path(args.out), classes=args.classes, weights=args.weights,
        val_dir=Path(args.val) if args.val else None,
        annotations_dir=Path(args.annotations) if args.annotations else None,
        val_annotations_dir=Path(args.val_annotations) if args.val_annotations else None, skip_bad=args.skip_bad,
        resume=args.resume, device=args.device, seed=args.seed, max_train_images=args.max_train_images,
        preset=args.preset, **chosen,
    ))
    print(f"best validation mAP {summary['best_val_map']:.3f}; model in {args.out}/model.pth")
    return 0


def _detector_eval(args: argparse.Namespace) -> int:
    from kukapick.detection.dataset import load_samples
    from kukapick.detection.evaluate import evaluate_detector, format_ap, plot_pr_curves
    from kukapick.detection.model import Detector

    detector = Detector.load(Path(args.model), classes=args.classes, device=args.device)
    samples, skipped = load_samples(Path(args.data), detector.config.classes,
                                    Path(args.annotations) if args.annotations else None, args.skip_bad)
    for problem in skipped:
        print(f"skipped: {problem}")
    if not samples:
        raise ValueError(f"no usable images in {args.data} to evaluate")
    report = {**evaluate_detector(detector, samples), "skipped_files": skipped}
    print(f"{report['images']} images: mAP@[.5:.95] {format_ap(report['map'])}, "
          + ", ".join(f"AP@{iou} {format_ap(ap)}" for iou, ap in report["ap"].items())
          + f"; {report['mean_inference_ms']:.0f} ms per image")
    for name, row in report["per_class"].items():
        counts = report["counts_score_0.95_iou_0.8"][name]
        print(f"  {name}: AP@0.8 {format_ap(row['ap_0.8'])}, TP {counts['tp']} FN {counts['fn']} FP {counts['fp']}"
              " (score > 0.95, IoU > 0.8)")
    if args.pr_png:
        plot_pr_curves(report, Path(args.pr_png))
    if args.json:
        write_json_atomic(Path(args.json), {k: v for k, v in report.items() if k != "pr_curves"})
    return 0


def _detector_predict(args: argparse.Namespace) -> int:
    from kukapick.detection.predict import predict_files

    for path, detections in predict_files(Path(args.model), [Path(i) for i in args.images], Path(args.out),
                                          score_threshold=args.score, classes=args.classes, device=args.device):
        print(json.dumps({"image": str(path), "detections": detections.to_json()}))
    return 0


def _mapping_dataset(args: argparse.Namespace) -> int:
    from kukapick.mapping.box_to_xy import record_dataset

    summary = record_dataset(Path(args.detector), args.samples, Path(args.out), seed=args.seed, workers=args.workers)
    print(f"wrote {summary['samples']} samples to {summary['out']}; detections missed: {summary['missed_detections']}")
    return 0


def _mapping_train(args: argparse.Namespace) -> int:
    from kukapick.mapping.box_to_xy import MappingTrainSettings, train_mapping

    report = train_mapping(MappingTrainSettings(Path(args.data), Path(args.out), hidden=tuple(args.hidden),
                                                seed=args.seed, restarts=args.restarts,
                                                per_class=not args.shared))
    for name in ("mlp", "geometric_baseline"):
        row = report[name]
        print(f"{name}: median {1000 * row['median_m']:.1f} mm, p95 {1000 * row['p95_m']:.1f} mm, "
              f"max {1000 * row['max_m']:.1f} mm on {row['n']} test samples")
    return 0


def _pipeline(args: argparse.Namespace) -> int:
    from kukapick.mapping.run_pipeline import SHIPPED_DQN, run_pipeline

    workdir = Path(args.workdir or f"runs/pipeline_{args.preset}")  # one per preset: see check_reusable
    report = run_pipeline(args.preset, workdir, json_path=Path(args.json) if args.json else None,
                          dqn=Path(args.dqn) if args.dqn else SHIPPED_DQN)
    print(f"pipeline ({args.preset}): picked {report['successes']}/{report['episodes']} with the detector and "
          f"mapping in the loop; failures {report['failures']}")
    return 0


def _report(args: argparse.Namespace) -> int:
    from kukapick import report

    root = Path(args.root)
    if args.summarise_run and not args.json:  # before reading the run: it may hold many files
        raise ValueError("--summarise-run needs --json PATH")
    if args.json and not args.summarise_run:
        raise ValueError("--json PATH goes with --summarise-run RUN (the report itself writes docs/RESULTS.md)")
    if args.summarise_run and args.check:  # a CI check would pass without checking anything
        raise ValueError("--check checks the committed results; it does not go with --summarise-run")
    if (args.record_machine or not args.summarise_run) and not (root / report.RESULTS_DIR).is_dir():
        raise FileNotFoundError(f"{root / report.RESULTS_DIR}: no such folder; run from the repository root or give --root DIR")
    if args.record_machine:
        write_json_atomic(root / report.RESULTS_DIR / "machine.json", report.machine_info())
    if args.summarise_run:
        summary = report.summarise_run(Path(args.summarise_run))
        write_json_atomic(Path(args.json), summary)
        print(f"{args.summarise_run}: {summary['files']} files over {summary['span_s']:.0f} s -> {args.json}")
        return 0
    if args.check:
        stale = report.stale(root)
        for path in stale:
            print(f"{path} is out of date: run kukapick report")
        return 1 if stale else 0
    for path in report.write(root):
        print(f"wrote {path}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="kukapick", description=__doc__)
    groups = parser.add_subparsers(dest="group", required=True, metavar="GROUP")

    env = groups.add_parser("env", help="the KukaPick-v0 environment").add_subparsers(
        dest="command", required=True, metavar="COMMAND")
    demo = env.add_parser("demo", help="scripted oracle picks over seeded episodes; prints the success count")
    demo.add_argument("--episodes", type=_positive_int, default=20, help="episodes to run")
    demo.add_argument("--seed", type=_seed, default=0, help="seed of the first episode (then +1 each)")
    demo.add_argument("--target", choices=("duck", "ball"), default=None, help="fix the target (default: drawn)")
    demo.add_argument("--json", type=_output_file, metavar="PATH", help="also write the summary as JSON")
    demo.set_defaults(func=_env_demo)
    render = env.add_parser("render", help="save the detector and observer camera views (RGB, depth, mask) as PNG")
    render.add_argument("--out", type=_output_dir, required=True, metavar="DIR", help="folder for the PNG files")
    render.add_argument("--seed", type=_seed, default=0, help="the episode's seed")
    render.set_defaults(func=_env_render)
    check = env.add_parser("check", help="run the gymnasium and stable-baselines3 environment checkers")
    check.set_defaults(func=_env_check)

    from kukapick.agents.evaluate import EVAL_FIRST_SEED, VIDEO_EPISODES
    from kukapick.agents.hyperparams import DEFAULT_HYPERPARAMS

    train = groups.add_parser("train", help="train a DQN reacher on KukaPick-v0")
    train.add_argument("--out", type=_output_dir, required=True, metavar="RUN", help="run folder (model, config, checkpoints, plots)")
    train.add_argument("--policy", choices=("default", "seed"), default="default",
                       help="seed: the original 3 x 10 tanh net on the 3-d observation")
    train.add_argument("--n-envs", type=_positive_int, default=1, help="training envs (SubprocVecEnv when > 1)")
    train.add_argument("--seed", type=_seed, default=0, help="seeds the envs, the network and the exploration")
    train.add_argument("--timesteps", type=_positive_int, default=None, help="default: n_timesteps of the YAML; on --resume, the run's own total")
    train.add_argument("--resume", action="store_true", help="continue from RUN/checkpoints/last.zip")
    train.add_argument("--conf", default=str(DEFAULT_HYPERPARAMS), help="zoo-format hyperparameter YAML")
    train.add_argument("--hp", nargs="*", default=[], metavar="KEY=VALUE", help="override hyperparameters")
    train.add_argument("--eval-every", type=_positive_int, metavar="STEPS",
                       help="periodic evaluation (best_model.zip, evaluations.npz) every STEPS steps "
                            "(default: 10000; on --resume, the run's own)")
    train.add_argument("--eval-episodes", type=_positive_int,
                       help="episodes per periodic evaluation (default: 20; on --resume, the run's own)")
    train.add_argument("--checkpoint-every", type=_positive_int, metavar="STEPS",
                       help="checkpoint for --resume every STEPS steps (default: 10000; on --resume, the run's own)")
    train.add_argument("--device", type=_device_or_auto, default="auto", help="torch device (cpu, cuda, auto)")
    train.add_argument("--no-progress", action="store_true", help="no progress bar")
    train.set_defaults(func=_train)

    evaluate = groups.add_parser("evaluate", help="pick-success evaluation of a trained DQN")
    evaluate.add_argument("--model", required=True, metavar="PATH", help="a DQN .zip")
    evaluate.add_argument("--episodes", type=_positive_int, default=100, help="seeded episodes to run")
    evaluate.add_argument("--perception", choices=("oracle", "detector"), default="oracle",
                          help="oracle: true positions; detector: camera -> detector -> box-to-XY MLP")
    evaluate.add_argument("--detector", metavar="RUN", help="detector run folder (with --perception detector)")
    evaluate.add_argument("--mapping", metavar="RUN", help="mapping run folder (with --perception detector)")
    evaluate.add_argument("--redetect-every", type=_positive_int, metavar="STEPS",  # no default: see _perception_options
                          help="run camera -> detector -> MLP again every STEPS steps"
                               " (with --perception detector; default 10)")
    evaluate.add_argument("--seed", type=_seed, default=EVAL_FIRST_SEED, help="seed of the first episode")
    evaluate.add_argument("--workers", type=_positive_int, default=1, help="parallel processes")
    evaluate.add_argument("--json", type=_output_file, metavar="PATH", help="write the report as JSON")
    evaluate.add_argument("--csv", type=_output_file, metavar="PATH",
                          help="write one row per episode as CSV (its stage columns include the reset's detection,"
                               " episode_ms leaves the reset out)")
    evaluate.add_argument("--video", type=_output_dir, metavar="DIR", help="save the first episodes as GIFs (observer camera)")
    evaluate.add_argument("--video-episodes", type=_positive_int, metavar="N",  # no default: refused without --video
                          help=f"how many GIFs --video saves (default {VIDEO_EPISODES})")
    evaluate.set_defaults(func=_evaluate)

    from kukapick.detection.presets import PRESETS

    detector = groups.add_parser("detector", help="Faster R-CNN: LabelImg datasets, training, mAP").add_subparsers(
        dest="command", required=True, metavar="COMMAND")
    dataset = detector.add_parser("dataset", help="render a LabelImg dataset from the detector camera")
    dataset.add_argument("--out", type=_output_dir, required=True, metavar="DIR",
                         help="new folder for train/, val/ and test/ LabelImg folders (refused if it holds a dataset)")
    dataset.add_argument("--images", type=_positive_int, default=1000, help="images to render")
    dataset.add_argument("--seed", type=_seed, default=0)
    dataset.add_argument("--no-distractors", action="store_true", help="only the duck and the ball in the tray")
    dataset.add_argument("--split", nargs=3, type=_fraction, default=(0.8, 0.1, 0.1), metavar=("TRAIN", "VAL", "TEST"),
                         help="fractions of the images for train/, val/ and test/")
    dataset.set_defaults(func=_detector_dataset)
    check = detector.add_parser("check", help="validate a LabelImg folder; non-zero exit when a file is bad")
    check.add_argument("--data", required=True, metavar="DIR", help="folder of images (and XML)")
    check.add_argument("--annotations", metavar="DIR", help="folder of the XML files, if not beside the images")
    check.add_argument("--classes", nargs="+", help="known classes (default: whatever the data holds)")
    check.add_argument("--json", type=_output_file, metavar="PATH", help="also write the full report (every bad file) as JSON")
    check.set_defaults(func=_detector_check)
    dtrain = detector.add_parser("train", help="fine-tune Faster R-CNN (ResNet-50 FPN by default)")
    dtrain.add_argument("--data", required=True, metavar="DIR", help="holds train/ and val/ LabelImg folders")
    dtrain.add_argument("--out", type=_output_dir, required=True, metavar="RUN",
                        help="run folder: model.pth + model.json (best epoch), last.pth (for --resume), train_summary.json")
    dtrain.add_argument("--classes", nargs="+", help="class names (default: collected from the data)")
    dtrain.add_argument("--preset", choices=sorted(PRESETS), default="full",
                        help="quick: a small CNN trained from scratch on a CPU; full: ResNet-50 FPN (default)")
    dtrain.add_argument("--backbone", choices=("resnet50", "mobilenet_v3", "tiny"), help="overrides the preset")
    dtrain.add_argument("--weights", default="none", help="none, coco, imagenet (local torch hub cache), a .pth or a run folder")
    dtrain.add_argument("--epochs", type=_positive_int, help="default: the preset's; on --resume, the run's own")
    dtrain.add_argument("--batch-size", type=_positive_int, help="default: the preset's; on --resume, the run's own")
    dtrain.add_argument("--learning-rate", type=_positive_float,
                        help="SGD's peak rate (default: the preset's; on --resume, the run's own)")
    dtrain.add_argument("--min-size", type=_positive_int, help="shorter image side inside the model, px "
                                                               "(default: the preset's)")
    dtrain.add_argument("--max-size", type=_positive_int, help="longer image side inside the model, px "
                                                               "(default: the preset's)")
    dtrain.add_argument("--max-train-images", type=_positive_int, help="train on the first N images only")
    dtrain.add_argument("--val", metavar="DIR", help="validation folder (default DATA/val)")
    dtrain.add_argument("--annotations", metavar="DIR", help="XML folder of the training images, if not beside them")
    dtrain.add_argument("--val-annotations", metavar="DIR",
                        help="XML folder of the validation images, if not beside them")
    dtrain.add_argument("--skip-bad", action="store_true", help="leave bad files out (each is listed)")
    dtrain.add_argument("--resume", action="store_true", help="continue from RUN/last.pth")
    dtrain.add_argument("--seed", type=_seed, default=0)
    dtrain.add_argument("--device", type=_device, default="cpu")
    dtrain.set_defaults(func=_detector_train)
    deval = detector.add_parser("eval", help="mAP, AP at IoU 0.5/0.8/0.85/0.9 per class, PR plot, speed")
    deval.add_argument("--model", required=True, metavar="RUN", help="run folder, model.pth or a detecto .pth")
    deval.add_argument("--data", required=True, metavar="DIR", help="a LabelImg folder to score (e.g. DATA/test)")
    deval.add_argument("--classes", nargs="+", help="needed for a bare detecto file")
    deval.add_argument("--annotations", metavar="DIR", help="XML folder, if not beside the images")
    deval.add_argument("--skip-bad", action="store_true", help="leave bad files out (each is listed)")
    deval.add_argument("--json", type=_output_file, metavar="PATH", help="write the scores (mAP, AP per IoU and class) as JSON")
    deval.add_argument("--pr-png", type=_output_file, metavar="PATH", help="precision-recall plot")
    deval.add_argument("--device", type=_device, default="cpu")
    deval.set_defaults(func=_detector_eval)
    predict = detector.add_parser("predict", help="draw boxes on images and print them as JSON")
    predict.add_argument("images", nargs="+", metavar="IMAGE", help="images to detect in (.png, .jpg)")
    predict.add_argument("--model", required=True, metavar="RUN", help="run folder, model.pth or a detecto .pth")
    predict.add_argument("--out", type=_output_dir, default="predictions", metavar="DIR", help="where the drawn images go")
    predict.add_argument("--score", type=_score, default=0.5, help="minimum score, 0 to 1")
    predict.add_argument("--classes", nargs="+", help="needed for a bare detecto file")
    predict.add_argument("--device", type=_device, default="cpu")
    predict.set_defaults(func=_detector_predict)

    mapping = groups.add_parser("mapping", help="box-to-table-XY model").add_subparsers(
        dest="command", required=True, metavar="COMMAND")
    mdata = mapping.add_parser("dataset", help="detector boxes of randomly placed objects beside their true XY")
    mdata.add_argument("--detector", required=True, metavar="RUN", help="the detector run whose boxes are recorded")
    mdata.add_argument("--samples", type=_positive_int, default=4000, help="detected boxes to record")
    mdata.add_argument("--out", type=_output_file, required=True, metavar="FILE", help=".npz to write (never overwritten)")
    mdata.add_argument("--seed", type=_seed, default=0)
    mdata.add_argument("--workers", type=_positive_int, default=1,
                       help="processes (the samples are the serial run's; boxes may differ by float rounding, ~1e-4 px)")
    mdata.set_defaults(func=_mapping_dataset)
    mtrain = mapping.add_parser("train", help="fit the 4-6-10-2 MLP; report errors beside the geometric baseline")
    mtrain.add_argument("--data", required=True, metavar="FILE", help="the .npz of `kukapick mapping dataset`")
    mtrain.add_argument("--out", type=_output_dir, required=True, metavar="RUN",
                        help="run folder: mapping.pth, report.json, error_histogram.png")
    mtrain.add_argument("--hidden", type=_positive_int, nargs="+", default=[6, 10], help="hidden layer sizes")
    mtrain.add_argument("--seed", type=_seed, default=0)
    mtrain.add_argument("--restarts", type=_positive_int, default=5, help="seeds fitted; the best on validation is kept")
    mtrain.add_argument("--shared", action="store_true", help="one MLP for all classes instead of one per class")
    mtrain.set_defaults(func=_mapping_train)

    pipeline = groups.add_parser("pipeline", help="from nothing: dataset, detector, mapping, then a DQN's pick "
                                                  "success with them in the loop")
    pipeline.add_argument("--preset", choices=("quick", "full"), default="quick")
    pipeline.add_argument("--workdir", type=_output_dir, metavar="DIR",
                          help="finished stages here are reused (default runs/pipeline_PRESET)")
    pipeline.add_argument("--json", type=_output_file, metavar="PATH", help="also write the evaluation report here")
    pipeline.add_argument("--dqn", metavar="ZIP",
                          help="the policy to evaluate (default: the shipped models/dqn_default.zip)")
    pipeline.set_defaults(func=_pipeline)

    report = groups.add_parser("report", help="regenerate docs/RESULTS.md and the README's results from docs/results",
                               description="Regenerate docs/RESULTS.md and the README's results table under --root from"
                                           " the JSON reports in docs/results (both pages are written in place); --check"
                                           " only compares and exits 1 if one is out of date, printing nothing when"
                                           " both are current.")
    report.add_argument("--check", action="store_true", help="exit 1 if a generated page is out of date")
    report.add_argument("--root", default=".", metavar="DIR", help="repository root (default: here)")
    report.add_argument("--record-machine", action="store_true", help="write docs/results/machine.json for this machine")
    report.add_argument("--summarise-run", metavar="RUN", help="write what a run folder's files tell as JSON (--json)")
    report.add_argument("--json", type=_output_file, metavar="PATH", help="where --summarise-run writes its summary")
    report.set_defaults(func=_report)

    from kukapick.sanet.cli import add_sanet_commands

    add_sanet_commands(groups)
    _show_defaults(parser)
    return parser


def _show_defaults(parser: argparse.ArgumentParser) -> None:
    """Append every option's default to its help, through all subcommands: argparse's own
    ArgumentDefaultsHelpFormatter shows it only for options with a help text."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for command in action.choices.values():
                _show_defaults(command)
        elif (action.option_strings and not any(action.default is empty for empty in (None, False, argparse.SUPPRESS))
              and action.default != [] and "default" not in (action.help or "")):
            action.help = f"{action.help} (default: %(default)s)" if action.help else "default: %(default)s"


@contextlib.contextmanager
def sigterm_interrupts() -> Iterator[None]:
    """Within, SIGTERM (``kill``, a job scheduler's stop) interrupts this process as Ctrl-C does: a long
    job then removes its temporary files (an SA-Net input cache's partial folder holds up to tens of GB)
    and the DQN trainer saves its checkpoint, where the default action would end the process on the
    spot. Forked worker processes inherit the handler; they end at once, as by default."""
    main_pid = os.getpid()

    def interrupt(signum: int, frame: object) -> None:
        if os.getpid() != main_pid:
            signal.signal(signum, signal.SIG_DFL)
            os.kill(os.getpid(), signum)
        raise KeyboardInterrupt(signal.Signals(signum).name)

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        with sigterm_interrupts():
            return args.func(args)
    except (ValueError, FileNotFoundError, FileExistsError, NotADirectoryError, IsADirectoryError,
            PermissionError) as error:  # each names its path or value
        print(f"kukapick: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("kukapick: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
