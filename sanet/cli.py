"""``kukapick sanet dataset|train|calibrate|baseline|eval|observe``: registered on the main parser by :func:`add_sanet_commands`."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

from kukapick.cli import _device, _fraction, _output_dir, _output_file, _positive_float, _positive_int, _seed
from kukapick.io import read_json, write_json_atomic

#: ``sanet observe``'s new episode without --shard: its seed and frames.
OBSERVE_SEED, OBSERVE_FRAMES = 1_000_000, 40


def _width_height(text: str, flag: str, example: str) -> tuple[int, int]:
    """``WIDTHxHEIGHT`` (pixels, each at least 16) as ``(width, height)``."""
    match = re.fullmatch(r"(\d+)x(\d+)", text)
    if not match or min(int(match[1]), int(match[2])) < 16:
        raise ValueError(f"{flag} must be WIDTHxHEIGHT in pixels, each at least 16, e.g. {example}; got {text!r}")
    return int(match[1]), int(match[2])


def _dataset(args: argparse.Namespace) -> int:
    from kukapick.mapping.run_pipeline import SHIPPED_DQN
    from kukapick.sanet.recording import SANET_CAMERA, RecordingConfig, record_dataset

    camera = SANET_CAMERA.resized(*_width_height(args.image_size, "--image-size", "480x360"))
    if args.dqn and args.dqn_fraction == 0:
        raise ValueError("--dqn names the DQN that drives --dqn-fraction of the episodes; with --dqn-fraction 0 it drives none")
    config = RecordingConfig(frames_per_episode=args.frames, dqn_fraction=args.dqn_fraction, condition=args.condition)
    dqn = None if args.dqn_fraction == 0 else Path(args.dqn) if args.dqn else SHIPPED_DQN
    manifest = record_dataset(Path(args.out), args.episodes, args.seed, config, dqn, camera, args.workers)
    print(f"{args.out}: {manifest['episodes']} episodes, {manifest['frames']} frames; frames per action "
          f"{manifest['frames_per_action']}, per heading {manifest['frames_per_theta']}; "
          f"{manifest['frames_outside_grid']} with the TCP outside the grid (labelled with its edge cell)")
    return 0


#: ``--threads`` of the commands that run SA-Net.
THREADS_HELP = ("torch CPU threads; 1 is much faster when another job holds a core (default: torch's own, a thread"
                " per core)")


def _set_threads(threads: int | None) -> None:
    """``--threads``: torch's CPU threads for this process (its default, one per core, when not given)."""
    if threads is not None:
        import torch

        torch.set_num_threads(threads)


def _train(args: argparse.Namespace) -> int:
    from kukapick.report import fold_count
    from kukapick.sanet.evaluate import fold_table
    from kukapick.sanet.train import train_sanet

    _set_threads(args.threads)

    report = train_sanet(Path(args.data), Path(args.out), folds=args.folds, preset=args.preset,
                         ablation=args.ablation, seed=args.seed, device=args.device, max_epochs=args.max_epochs,
                         only_folds=args.only_folds, precision=args.precision,
                         occlusion_fraction=args.occlusion_fraction, lr=args.lr, compile_step=args.compile,
                         frame_hw=None if args.frame_size is None else _width_height(args.frame_size, "--frame-size", "80x60")[::-1])
    print(fold_table(report))
    print(f"training time {report['train_seconds'] / 60:.1f} min over {fold_count(report['folds_run'])}")
    return 0


def _calibrate(args: argparse.Namespace) -> int:
    from kukapick.sanet.evaluate import fold_table
    from kukapick.sanet.train import calibrate_run

    _set_threads(args.threads)
    for run in args.run:
        print(fold_table(calibrate_run(Path(run), args.device)))
    return 0


def _baseline(args: argparse.Namespace) -> int:
    from kukapick.sanet.evaluate import CENTROID_CALIBRATION_EPISODES, centroid_robustness, format_table
    from kukapick.sanet.recording import dataset_settings, list_shards

    recording = dataset_settings(Path(args.data))  # first: it names a file or a missing folder as such
    calibrated_on = min(CENTROID_CALIBRATION_EPISODES, len(list_shards(Path(args.data))))
    calibration = {"data": args.data, "episodes": calibrated_on, "recording": recording}
    earlier = _earlier_baseline(args, calibration)  # before minutes of scoring
    results = centroid_robustness(Path(args.data), [Path(path) for path in args.test_data], args.seed)
    print(format_table({f"centroid, {name} ({result['samples']} samples)": result["centroid"]
                        for name, result in results.items()},
                       f"the centroid baseline, calibrated on {args.data}'s first {calibrated_on} episodes: accuracy (%)"))
    if args.json:
        write_json_atomic(Path(args.json), {"calibration": calibration, "seed": args.seed,
                                            "robustness": (earlier or {}).get("robustness", {}) | results})
    return 0


def _earlier_baseline(args: argparse.Namespace, calibration: dict) -> dict | None:
    """``sanet baseline --json PATH --merge``: the earlier baseline scores in PATH that this call adds to, or None
    when there are none (no ``--merge``, or no file yet); a file of another calibration or seed is refused, since
    its sets' scores would sit beside scores of another tracker."""
    earlier = _earlier_json(args, "sanet baseline", {"calibration": dict, "seed": int, "robustness": dict})
    if earlier is None:
        return None
    was = earlier["calibration"]
    differences = [f"{key} {was.get(key)!r} against {calibration[key]!r}" for key in ("data", "episodes")
                   if was.get(key) != calibration[key]]
    if was.get("recording") != calibration["recording"]:
        differences.append(f"the calibration data's settings ({Path(calibration['data']) / 'dataset.json'})")
    if earlier["seed"] != args.seed:
        differences.append(f"--seed {earlier['seed']} against {args.seed}")
    if differences:
        raise ValueError(f"{args.json} holds a baseline calibrated otherwise ({'; '.join(differences)}): --merge adds"
                         " only scores of the same tracker; write another --json")
    return earlier


def _eval(args: argparse.Namespace) -> int:
    from kukapick.sanet.evaluate import (THESIS, check_test_set_names, errors_by_heading, fold_table, format_table,
                                         hidden_gripper_errors, plot_confusions, robustness, run_model_config,
                                         state_errors)
    from kukapick.sanet.recording import dataset_settings
    from kukapick.report import fold_count
    from kukapick.sanet.train import RUN_METADATA_KEYS, read_report

    _set_threads(args.threads)
    # checked before minutes of scoring: the test sets' names, the --merge file, --keep-main
    check_test_set_names([Path(test_set) for test_set in args.test_data or ()])
    earlier = _earlier_eval(args)
    if args.keep_main:
        _check_keep_main(args, earlier)
    reports = {run: read_report(Path(run)) for run in args.run}
    first = args.run[0]
    print(fold_table(reports[first]))
    # The JSON's keys are written sorted: "main_run" keeps which run came first (the report's main table).
    payload: dict = {"runs": {}, "thesis": THESIS, "main_run": first}
    for run, report in reports.items():
        payload["runs"][run] = {key: report[key] for key in ("settings", "samples", "episodes", "folds_run",
                                                             "per_fold_accuracy_percent", "mean_accuracy_percent",
                                                             "sd_accuracy_percent", "train_seconds", *RUN_METADATA_KEYS,
                                                             "per_fold_accuracy_as_trained_percent",
                                                             "vote_sharpness_per_fold", "calibration_seconds")
                                     if key in report}
        payload["runs"][run]["model"] = run_model_config(Path(run))
        # each run's own, so that merged ablation rows keep theirs; the top level is the first run's
        payload["runs"][run]["state_errors"] = state_errors(Path(run))
        payload["runs"][run]["errors_by_heading"] = errors_by_heading(Path(run))
        recorded = dataset_settings(Path(report["settings"]["data"]))
        payload["runs"][run]["recording"] = recorded["config"] | {"image_size": [recorded["camera"]["width"],
                                                                                 recorded["camera"]["height"]]}
        payload["runs"][run]["recording_seed"] = recorded["seed"]
    if len(reports) > 1:
        rows = {f"{run}: {report['settings']['ablation']}, {report['episodes']} episodes ({fold_count(report['folds_run'])})":
                report["per_fold_accuracy_percent"] for run, report in reports.items()}
        print()
        print(format_table(rows, "ablations: held-out accuracy (%), mean ± SD over folds"))
    if args.confusion_dir:
        for path in plot_confusions(Path(first), Path(args.confusion_dir)):
            print(f"wrote {path}")
    payload["state_errors"] = payload["runs"][first]["state_errors"]
    print()
    for name, errors in payload["state_errors"].items():
        print(f"{name}: {errors['error_percent']:.1f}% wrong, {errors['neighbour_percent_of_errors']:.0f}% of them the "
              f"neighbouring cell; {errors['near_face_percent_of_samples']:.0f}% of the held-out samples lie within 1 cm of a cell face")
        if "tcp_error_mm_mean" in errors:
            print(f"   voted TCP off by {errors['tcp_error_mm_mean']:.1f} mm on average (median "
                  f"{errors['tcp_error_mm_median']:.1f}); its cell alone is right for {errors['voted_cell_accuracy_percent']:.1f}%")
    print()
    for scores in payload["runs"][first]["errors_by_heading"]:
        print(f"pointing {scores['heading']} ({scores['percent_of_samples']:.1f}% of the samples): {_xyz_text(scores)}")
    hidden = payload["runs"][first]["hidden_gripper"] = hidden_gripper_errors(Path(first))  # reads every mask
    print(f"gripper hidden (under {hidden['max_visible_px']} px in frame t) in {hidden['hidden']['percent_of_samples']:.1f}%"
          f" of the samples: {_xyz_text(hidden['hidden'])}; where it shows: {_xyz_text(hidden['visible'])}")
    # the main run's scores stay; a later run keeps its own beside them
    kept = _kept_set_scores(earlier, first, reports[first]) if args.keep_main else {}
    if unscored := sorted(set(kept) - {Path(test_set).name for test_set in args.test_data or ()}):
        print(f"keeping {first}'s scores on {', '.join(unscored)} from {args.json} (the same fold models)")
    if args.test_data:
        results = robustness(Path(first), [Path(path) for path in args.test_data], device=args.device)
        if args.keep_main:
            payload["runs"][first]["robustness"] = kept | results
        else:
            payload["robustness"], payload["robustness_run"] = results, first
        rows = {}
        for name, result in results.items():
            rows[f"SA-Net, {name} ({result['samples']} samples)"] = result["sanet"]
            rows[f"centroid, {name}"] = result["centroid"]
        print()
        print(format_table(rows, f"robustness: accuracy (%) of {first}'s fold models and the centroid baseline"))
    elif kept:
        payload["runs"][first]["robustness"] = kept
    if args.json:
        if earlier is not None:
            # Runs evaluated earlier whose folders are gone keep their rows (and the robustness sets their
            # scores, unless scored again); these runs' rows replace theirs.
            payload["runs"] |= {run: result for run, result in earlier["runs"].items() if run not in payload["runs"]}
            if "robustness" not in payload:
                payload |= {key: earlier[key] for key in ("robustness", "robustness_run") if key in earlier}
            if args.keep_main:
                payload |= {key: earlier[key] for key in ("main_run", "state_errors") if key in earlier}
        write_json_atomic(Path(args.json), payload)
    return 0


def _kept_set_scores(earlier: dict | None, run: str, report: dict) -> dict:
    """``run``'s robustness scores in the earlier eval JSON it is merged into, where its fold models are the ones
    scored then (its settings, folds and held-out accuracy per fold the same), or {}: a set it is not scored on
    again keeps them."""
    before = ((earlier or {}).get("runs") or {}).get(run) or {}
    same_models = all(before.get(key) == report.get(key) for key in ("settings", "folds_run", "per_fold_accuracy_percent"))
    return dict(before.get("robustness") or {}) if same_models else {}


def _xyz_text(scores: dict) -> str:
    """"X / Y / Z 97.1 / 95.0 / 96.2%" from an accuracy row of ``sanet eval``, or "no samples"."""
    if scores["x"] is None:
        return "no samples"
    return f"X / Y / Z {scores['x']:.1f} / {scores['y']:.1f} / {scores['z']:.1f}%"


def _earlier_eval(args: argparse.Namespace) -> dict | None:
    """``sanet eval --json PATH --merge``: the earlier eval in PATH it adds to, or None when there is none
    (no ``--merge``, or no file yet); a file that is not one is refused."""
    return _earlier_json(args, "sanet eval", {"runs": dict})


def _earlier_json(args: argparse.Namespace, command: str, fields: dict[str, type]) -> dict | None:
    """``COMMAND --json PATH --merge``: the JSON an earlier ``command`` wrote to PATH, which this call adds to, or
    None when there is none (no ``--merge``, or no file yet); a file without ``fields`` of their types is refused."""
    if args.merge and not args.json:
        raise ValueError(f"--merge adds to the --json file of an earlier {command}: give --json PATH")
    if not (args.merge and Path(args.json).is_file()):
        return None
    earlier = read_json(Path(args.json))
    if not (isinstance(earlier, dict) and all(isinstance(earlier.get(name), kind) for name, kind in fields.items())):
        names = [f"'{name}'" for name in fields]
        listed = " and ".join([", ".join(names[:-1]), names[-1]] if len(names) > 1 else names)
        raise ValueError(f"{args.json} holds no {listed} of an earlier {command}: --merge adds to such a file")
    return earlier


def _check_keep_main(args: argparse.Namespace, earlier: dict | None) -> None:
    """``sanet eval --keep-main``: the ``--json`` it merges into (``earlier``) must name a main run among
    its runs; the main run's confusion matrices are not written from this call's first run (its
    robustness scores, with ``--test-data``, are that run's own)."""
    if not args.merge or not args.json:
        raise ValueError("--keep-main keeps the main run of the --json file it merges into: give --json PATH --merge")
    if args.confusion_dir:
        raise ValueError("--keep-main adds later runs: the main run's confusion matrices (--confusion-dir) stay as they are")
    if (earlier or {}).get("main_run") not in (earlier or {}).get("runs", {}):
        raise ValueError(f"{args.json} names no main run among its runs ('main_run'): nothing to keep")


def _record_episode(frames: int, seed: int, camera) -> dict:
    from kukapick.sanet.recording import EpisodeRecorder, RecordingConfig

    recorder = EpisodeRecorder(RecordingConfig(frames_per_episode=frames, dqn_fraction=0.0), camera=camera)
    arrays = recorder.record(seed)
    recorder.close()
    return arrays


def _refuse_training_episodes(observer, model: str, shards: list[Path], folder: Path | None, seed: int) -> None:
    """``sanet observe`` on an episode the model trained on would report its fit, not its agreement: refused,
    where the model's training episodes are known (``SANetObserver.training_episode_seeds``)."""
    from kukapick.sanet.recording import dataset_settings, episode_seed, shard_index

    trained = observer.training_episode_seeds
    if trained is None:
        return
    if folder is None:
        if seed in trained:
            raise ValueError(f"--seed {seed} is episode {seed - trained.start} of {model}'s training data (episode "
                             f"seeds {trained.start}-{trained.stop - 1}): give another --seed")
        return
    data_seed = dataset_settings(folder)["seed"]
    for shard in shards:
        index = shard_index(shard)
        if index is None:  # which episode it holds is then unknown
            raise ValueError(f"--shard {shard}: not named as `kukapick sanet dataset` names its episodes "
                             "(episode_NNNNN.npz), so whether it is one of the model's training episodes is unknown")
        if episode_seed(data_seed, index) in trained:
            raise ValueError(f"--shard {shard} is an episode of {model}'s training data (episode seed "
                             f"{episode_seed(data_seed, index)}, of {trained.start}-{trained.stop - 1}): observe "
                             "a test set's episodes (`kukapick sanet dataset` with another --seed)")


def _observe(args: argparse.Namespace) -> int:
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    from kukapick.sanet.observer import SANetObserver, rows_to_csv
    from kukapick.sanet.recording import dataset_camera, load_shard

    _set_threads(args.threads)
    if args.shard and (args.seed is not None or args.frames is not None):
        raise ValueError("--seed and --frames describe the episode recorded without --shard; the shards are recorded already")
    frames = OBSERVE_FRAMES if args.frames is None else args.frames
    if not args.shard and frames < 2 * args.gap + 1:  # before minutes of recording
        raise ValueError(f"--frames {frames} holds no frame triple t-{2 * args.gap}, t-{args.gap}, t of --gap {args.gap}:"
                         f" give at least {2 * args.gap + 1}")
    seed = OBSERVE_SEED if args.seed is None else args.seed
    # the camera that rendered the frames: the shards' dataset's, or else the model's training data's,
    # with which the episode is recorded
    for shard in args.shard or ():
        if not Path(shard).is_file():  # before its folder's dataset.json is read (a folder's parent's, say)
            raise FileNotFoundError(f"--shard {shard}: no such episode file (give DIR/episode_*.npz)")
    folders = {Path(shard).parent for shard in args.shard or ()}
    if len(folders) > 1:
        raise ValueError(f"--shard takes episodes of one dataset folder, got {len(folders)}: "
                         f"{', '.join(sorted(map(str, folders)))}")
    folder = folders.pop() if folders else None
    camera = None if folder is None else dataset_camera(folder)
    observer = SANetObserver(Path(args.model), gap=args.gap, device=args.device, camera=camera)
    _refuse_training_episodes(observer, args.model, [Path(shard) for shard in args.shard or ()], folder, seed)
    if args.shard:
        episodes = ((Path(shard).stem, load_shard(Path(shard))) for shard in args.shard)
    else:
        # Recorded in a child process, so that the observing process holds SA-Net and the frames, not
        # PyBullet and its renderer: its peak memory is then the observer's own (the thesis's Table 4.13).
        with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
            episodes = [(f"seed {seed}", pool.submit(_record_episode, frames, seed, observer.camera).result())]
    rows, summary = observer.observe_episodes(episodes)
    summary["seed"] = None if args.shard else seed
    summary["data"] = None if folder is None else str(folder)
    summary["model"] = args.model
    rows_to_csv(rows, Path(args.out))
    agreement = ", ".join(f"{name} {value:.3f}" for name, value in summary["agreement"].items() if value is not None)
    if summary["action_agreement_steady"] is not None:
        agreement += f" (action {summary['action_agreement_steady']:.3f} over the {summary['steady_steps']} steps of one action)"
    print(f"{args.out}: {summary['episodes']} episode(s), {summary['steps']} steps; agreement with the simulator: "
          f"{agreement}; {summary['mean_ms_per_observation']:.1f} ms per observation, "
          f"peak memory {summary['peak_memory_bytes'] / 1e6:.0f} MB")
    if args.json:
        write_json_atomic(Path(args.json), summary)
    return 0


def add_sanet_commands(groups: argparse._SubParsersAction) -> None:
    """Add the ``sanet`` group to the main parser's groups."""
    from kukapick.sanet.settings import ABLATIONS, CONDITIONS, PRECISIONS, PRESETS

    sanet = groups.add_parser("sanet", help="SA-Net: the arm's state and action from RGB-D frames").add_subparsers(
        dest="command", required=True, metavar="COMMAND")

    dataset = sanet.add_parser("dataset", help="record observer-camera episodes with simulator labels (NPZ shards)")
    dataset.add_argument("--out", type=_output_dir, required=True, metavar="DIR",
                         help="folder of episode_*.npz shards and dataset.json; an unfinished recording resumes")
    dataset.add_argument("--episodes", type=_positive_int, required=True, help="episodes to record")
    dataset.add_argument("--seed", type=_seed, default=0)
    dataset.add_argument("--frames", type=int, default=40, help="frames per episode (the quick set: 6000 episodes of 12)")
    dataset.add_argument("--condition", choices=CONDITIONS, default="normal",
                         help="robustness sets: a look-alike distractor, ~50%% occlusion, light halved")
    dataset.add_argument("--dqn", metavar="ZIP",
                         help="DQN driving some episodes (default: the shipped models/dqn_default.zip, from any folder)")
    dataset.add_argument("--dqn-fraction", type=_fraction, default=0.2, help="share of episodes the DQN drives")
    dataset.add_argument("--image-size", default="320x240", metavar="WxH",
                         help="the observer camera's frame size (default: %(default)s)")
    dataset.add_argument("--workers", type=int, default=1, help="episodes recorded at once, one process each")
    dataset.set_defaults(func=_dataset)

    train = sanet.add_parser("train", help="stratified k-fold training with early stopping")
    train.add_argument("--data", required=True, metavar="DIR", help="a folder of `kukapick sanet dataset`")
    train.add_argument("--out", type=_output_dir, required=True, metavar="RUN", help="a finished or half-finished run here resumes")
    train.add_argument("--folds", type=int, default=5,
                       help="cross-validation folds, at least 2 (--only-folds N trains only the first N)")
    train.add_argument("--only-folds", type=int, metavar="K", help="train only the first K folds (ablations)")
    train.add_argument("--preset", choices=sorted(PRESETS), default="quick")
    train.add_argument("--ablation", choices=ABLATIONS, default="none")
    train.add_argument("--max-epochs", type=int, help="override the preset's epoch limit")
    train.add_argument("--occlusion-fraction", type=_fraction, metavar="F",
                       help="train on this share of samples with the gripper half-occluded (override the preset's)")
    train.add_argument("--lr", type=_positive_float, help="override the preset's learning rate (Adam)")
    train.add_argument("--frame-size", metavar="WxH", help="override the preset's masked frame size (the bottom stream's input)")
    train.add_argument("--seed", type=_seed, default=0)
    train.add_argument("--device", type=_device, default="cpu", help="torch device, e.g. cuda")
    train.add_argument("--threads", type=_positive_int, help=THREADS_HELP)
    train.add_argument("--precision", choices=PRECISIONS, default="auto",
                       help="the training step's compute type; auto: bf16 where the CPU or GPU has it natively")
    train.add_argument("--compile", action=argparse.BooleanOptionalAction, default=True,
                       help="compile the training step with torch.compile (a float32 step 1.1-1.2x faster on "
                            "2-core CPUs, benchmarks/sanet_train_step.py; the first run on a machine spends 40-90 s compiling)")
    train.set_defaults(func=_train)

    calibrate = sanet.add_parser("calibrate", help="choose the vote sharpness of runs trained before training did it")
    calibrate.add_argument("--run", required=True, nargs="+", metavar="RUN", help="runs of `kukapick sanet train`")
    calibrate.add_argument("--device", type=_device, default="cpu")
    calibrate.add_argument("--threads", type=_positive_int, help=THREADS_HELP)
    calibrate.set_defaults(func=_calibrate)

    baseline = sanet.add_parser("baseline", help="the centroid-tracking baseline alone on robustness sets")
    baseline.add_argument("--data", required=True, metavar="DIR",
                          help="training data: the baseline is calibrated on its first episodes")
    baseline.add_argument("--test-data", required=True, nargs="+", metavar="DIR", help="the sets to score")
    baseline.add_argument("--seed", type=_seed, default=0, help="a run's --seed: which frame triples are scored")
    baseline.add_argument("--json", type=_output_file, metavar="PATH", help="also write the scores as JSON")
    baseline.add_argument("--merge", action="store_true",
                          help="keep the sets already in --json (of the same calibration) that this call does not score")
    baseline.set_defaults(func=_baseline)
    evaluate = sanet.add_parser("eval", help="accuracy tables per fold, ablations, robustness, confusion PNGs")
    evaluate.add_argument("--run", required=True, nargs="+", metavar="RUN", help="one run, or several for the ablation table")
    evaluate.add_argument("--test-data", nargs="+", metavar="DIR", help="robustness sets (with the centroid baseline)")
    evaluate.add_argument("--confusion-dir", type=_output_dir, metavar="DIR", help="write sanet_confusion_<head>.png here")
    evaluate.add_argument("--json", type=_output_file, metavar="PATH", help="write the tables' figures as JSON")
    evaluate.add_argument("--merge", action="store_true",
                          help="keep the runs (and robustness scores) already in --json that this call does not replace")
    evaluate.add_argument("--keep-main", action="store_true",
                          help="with --merge: --json's main run stays its main run (its table, state errors, confusion "
                               "matrices and robustness scores); these runs join it as later runs (with --test-data, "
                               "the first one's robustness scores are its own)")
    evaluate.add_argument("--device", type=_device, default="cpu")
    evaluate.add_argument("--threads", type=_positive_int, help=THREADS_HELP)
    evaluate.set_defaults(func=_eval)

    observe = sanet.add_parser("observe", help="estimated (state, action) per step of an episode beside the truth, as CSV")
    observe.add_argument("--model", required=True, metavar="PT", help="a fold's model.pt")
    observe.add_argument("--out", type=_output_file, required=True, metavar="CSV",
                         help="per step: the estimated state and action beside the simulator's")
    observe.add_argument("--shard", nargs="+", metavar="NPZ",
                         help="episode shards of one dataset; by default a new episode is recorded")
    # no defaults here: both are refused with --shard (see _observe)
    observe.add_argument("--seed", type=_seed, help=f"the new episode's seed (default {OBSERVE_SEED}); dataset episodes"
                         " use --seed * 100003 + index; the model's own training episodes are refused where its checkpoint or run"
                         " folder names its data")
    observe.add_argument("--frames", type=int, help=f"the new episode's frames (default {OBSERVE_FRAMES})")
    observe.add_argument("--gap", type=int, default=2,
                         help="frames t-2g, t-g, t (2-6); the estimate lags an action change by up to 2g steps")
    observe.add_argument("--json", type=_output_file, metavar="PATH", help="also write the summary (agreement, timing) as JSON")
    observe.add_argument("--device", type=_device, default="cpu")
    observe.add_argument("--threads", type=_positive_int, help=THREADS_HELP)
    observe.set_defaults(func=_observe)
