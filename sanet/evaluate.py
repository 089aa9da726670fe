"""``kukapick sanet eval``: the thesis's tables for trained SA-Net runs.

- Per-fold and mean +- SD held-out accuracy of X, Y, Z, theta, action (the shape of Table 4.3), and a
  confusion-matrix PNG per head over all folds' held-out predictions.
- Several runs (one per ``--ablation``) -> one table, as Tables 4.7-4.10.
- Robustness sets (Tables 4.5 and 4.6): each fold's model on test sets recorded with
  ``kukapick sanet dataset --condition ...``, beside the centroid-tracking baseline on the same sets.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from kukapick.io import read_json, save_figure_atomic
from kukapick.sanet.centroid import CentroidTracker, centroid_predictions
from kukapick.sanet.inputs import Sample, ShardStream, index_samples
from kukapick.sanet.labels import GRID, HEAD_NAMES, HEADING_NAMES, NUM_CLASSES, accuracy_by_head
from kukapick.envs.camera import Camera
from kukapick.envs.kuka_pick_env import ACTION_NAMES
from kukapick.sanet.recording import dataset_camera, dataset_settings, episode_seeds, list_shards, load_shard
from kukapick.sanet.train import fold_splits, load_model, predict_stream, read_report

CLASS_NAMES = {"theta": HEADING_NAMES, "action": ACTION_NAMES}
#: The centroid baseline's calibration: a training set's first episodes.
CENTROID_CALIBRATION_EPISODES = 30
#: Table 4.3 of the thesis (PhantomX arm, held-out folds), mean accuracy in percent.
THESIS_ARM_PERCENT = {"x": 97.638, "y": 95.21, "z": 96.164, "theta": 98.172, "action": 99.132}
#: The thesis's other figures our reports stand beside: Tables 4.12 (memory) and 4.13 (prediction time).
THESIS = {"arm_percent": THESIS_ARM_PERCENT, "memory_mb": 742, "prediction_s_yolo": 1.1, "prediction_s_retinanet": 6.0}


def accuracy_percent(predicted: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    return {name: 100 * share for name, share in accuracy_by_head(predicted, truth).items()}


def format_table(rows: dict[str, dict[str, list[float]]], title: str) -> str:
    """Markdown table: one row per entry, ``mean +- SD`` per head from a list of per-fold values."""
    lines = [f"**{title}**", "", "| | " + " | ".join(HEAD_NAMES) + " |", "|---" * (len(HEAD_NAMES) + 1) + "|"]
    for label, values in rows.items():
        cells = []
        for name in HEAD_NAMES:
            column = values[name]
            sd = np.std(column, ddof=1) if len(column) > 1 else 0.0
            cells.append(f"{np.mean(column):.2f} ± {sd:.2f}" if len(column) > 1 else f"{np.mean(column):.2f}")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def fold_table(report: dict) -> str:
    """Table 4.3's shape: a row per fold, then mean +- SD."""
    table = report["per_fold_accuracy_percent"]
    lines = ["| fold | " + " | ".join(HEAD_NAMES) + " |", "|---" * (len(HEAD_NAMES) + 1) + "|"]
    for fold in range(report["folds_run"]):
        lines.append(f"| {fold + 1} | " + " | ".join(f"{table[name][fold]:.2f}" for name in HEAD_NAMES) + " |")
    mean, sd = report["mean_accuracy_percent"], report["sd_accuracy_percent"]
    if report["folds_run"] > 1:
        lines.append("| mean ± SD | " + " | ".join(f"{mean[name]:.2f} ± {sd[name]:.2f}" for name in HEAD_NAMES) + " |")
    else:  # one fold has no spread to show
        lines.append("| mean (one fold: no SD) | " + " | ".join(f"{mean[name]:.2f}" for name in HEAD_NAMES) + " |")
    lines.append("| thesis (PhantomX arm) | " + " | ".join(f"{THESIS_ARM_PERCENT[name]:.2f}" for name in HEAD_NAMES) + " |")
    return "\n".join(lines)


def _scored_folds(run: Path) -> list[tuple[int, Path]]:
    """The run's folds with held-out predictions: (fold index, its ``test_predictions.npz``), in fold order."""
    paths = Path(run).glob("fold_*/test_predictions.npz")
    return sorted((int(path.parent.name.removeprefix("fold_")), path) for path in paths)


def held_out_arrays(run: Path) -> dict[str, np.ndarray]:
    """Every fold's held-out arrays (``fold_*/test_predictions.npz``), concatenated in fold order:
    ``predicted`` and ``truth`` labels ``(N, 5)`` and, where every fold has the vote branch, its
    ``tcp_m`` and the ``true_tcp_m`` ``(N, 3)`` (world m)."""
    folds = []
    for _, path in _scored_folds(run):
        with np.load(path) as archive:
            folds.append({name: archive[name] for name in archive.files})
    if not folds:
        raise FileNotFoundError(f"{run}: no fold_*/test_predictions.npz; is the run trained?")
    shared = set.intersection(*(set(fold) for fold in folds))
    return {name: np.concatenate([fold[name] for fold in folds]) for name in sorted(shared)}


def fold_model_paths(run: Path) -> list[Path]:
    """The ``model.pt`` of each scored fold, in fold order (a fold still training has its best epoch's
    ``model.pt``, uncalibrated, and no held-out predictions yet)."""
    paths = [path.parent / "model.pt" for _, path in _scored_folds(run)]
    if not paths:
        raise FileNotFoundError(f"{run}: no fold_*/test_predictions.npz; is the run trained?")
    return paths


def run_model_config(run: Path) -> dict:
    """The network configuration (:class:`~kukapick.sanet.model.SANetConfig` as a dict) of a run's first fold."""
    return load_model(fold_model_paths(run)[0])[0].config.to_dict()


def _run_samples(run: Path) -> tuple[list[Path], list[Sample]]:
    """The shards of a run's data and every sample the run indexed from them (its seed's)."""
    settings = read_report(run)["settings"]
    shards = list_shards(Path(settings["data"]))
    return shards, index_samples(shards, settings["seed"])


def state_errors(run: Path, near_m: float = 0.01) -> dict[str, dict[str, float]]:
    """Where the grid-cell heads go wrong, per axis: the held-out error rate, the share of the errors
    that name a neighbouring cell, and the share of the held-out samples whose TCP lies within ``near_m``
    of a cell face along that axis (where a centimetre of error changes the cell). With the vote branch,
    also the voted TCP's mean and median absolute error (mm) and the accuracy of its cell alone."""
    arrays, samples, _ = _checked_held_out(run)
    predicted, truth = arrays["predicted"], arrays["truth"]
    voted = (arrays["tcp_m"], arrays["true_tcp_m"]) if "tcp_m" in arrays else None
    near_face = GRID.distance_to_face_m(np.array([sample.tcp_m for sample in samples])) < near_m
    voted_cells = None if voted is None else np.array([GRID.cell(point) for point in voted[0]])
    result = {}
    for axis, name in enumerate(("x", "y", "z")):
        wrong = predicted[:, axis] != truth[:, axis]
        neighbour = np.abs(predicted[:, axis] - truth[:, axis]) == 1
        result[name] = {"error_percent": float(100 * wrong.mean()),
                        "neighbour_percent_of_errors": float(100 * neighbour.sum() / max(wrong.sum(), 1)),
                        "near_face_percent_of_samples": float(100 * near_face[:, axis].mean())}
        if voted is not None:
            error_mm = 1000 * np.abs(voted[0][:, axis] - voted[1][:, axis])
            result[name] |= {"tcp_error_mm_mean": float(error_mm.mean()), "tcp_error_mm_median": float(np.median(error_mm)),
                             "voted_cell_accuracy_percent": float(100 * np.mean(voted_cells[:, axis] == truth[:, axis]))}
    return result


def held_out_samples(run: Path) -> tuple[list[Sample], list[Path]]:
    """The samples behind :func:`held_out_arrays`' rows, in its order (each scored fold's test rows as
    :func:`~kukapick.sanet.train.fold_splits` cuts them from the run's data), and the data's shards."""
    report = read_report(run)
    settings = report["settings"]
    shards, samples = _run_samples(run)
    if report.get("episodes") not in (None, len(shards)):  # `sanet dataset` with other --episodes into its folder
        raise ValueError(f"{run} was trained on {report['episodes']} episodes of {settings['data']}, which holds"
                         f" {len(shards)} now (recorded again with other --episodes): score it on the data it was"
                         " trained on, and record other sets into another --out")
    tests = [test for _, _, test in fold_splits(samples, settings["folds"], settings["seed"],
                                                  settings["train"]["validation_fraction"])]
    rows = np.concatenate([tests[fold] for fold, _ in _scored_folds(run)])
    return [samples[row] for row in rows], shards


def _checked_held_out(run: Path) -> tuple[dict[str, np.ndarray], list[Sample], list[Path]]:
    """:func:`held_out_arrays` and :func:`held_out_samples`, checked to hold the same labels row by row."""
    arrays = held_out_arrays(run)
    samples, shards = held_out_samples(run)
    if not np.array_equal(np.array([sample.labels for sample in samples]).reshape(-1, 5), arrays["truth"]):
        raise ValueError(f"{run}: its held-out predictions do not match the folds cut from its data now"
                         " (was the data recorded again, or the run trained on other folds?)")
    return arrays, samples, shards


def _state_accuracy(predicted: np.ndarray, truth: np.ndarray, where: np.ndarray) -> dict[str, float]:
    """X, Y, Z accuracy (%) on the rows ``where`` is true (None where there are none), and their share of
    all rows (%)."""
    accuracy = accuracy_by_head(predicted[where], truth[where]) if where.any() else None
    return {"percent_of_samples": float(100 * where.mean())} | {
        name: None if accuracy is None else 100 * accuracy[name] for name in ("x", "y", "z")}


def errors_by_heading(run: Path) -> list[dict]:
    """One row per true heading, in :data:`~kukapick.sanet.labels.HEADING_NAMES`' order: its ``heading``,
    its share of the held-out samples and the X, Y, Z accuracy on them (%), and with the vote branch the
    voted TCP's mean error per axis (``tcp_error_mm_mean``, x, y, z). Which way the gripper points decides
    how much of it the observer sees."""
    arrays = held_out_arrays(run)
    predicted, truth = arrays["predicted"], arrays["truth"]
    rows = []
    for heading, name in enumerate(HEADING_NAMES):
        where = truth[:, 3] == heading
        rows.append({"heading": name} | _state_accuracy(predicted, truth, where))
        if "tcp_m" in arrays and where.any():
            error_mm = 1000 * np.abs(arrays["tcp_m"][where] - arrays["true_tcp_m"][where]).mean(0)
            rows[-1]["tcp_error_mm_mean"] = [float(value) for value in error_mm]
    return rows


#: A gripper that shows fewer pixels than this in frame t (its mask at the recording's size) counts as
#: hidden: the arm's own links stand between it and the observer.
HIDDEN_GRIPPER_PX = 20


def hidden_gripper_errors(run: Path, max_visible_px: int = HIDDEN_GRIPPER_PX) -> dict:
    """The held-out X, Y, Z accuracy (%) where the gripper shows fewer than ``max_visible_px`` pixels in
    frame t (``hidden``; phase I's fallback projects its links all the same) and where it shows more
    (``visible``), with their shares of the samples, and the headings of the hidden ones (% of them).
    Reads every shard's gripper masks."""
    arrays, samples, shards = _checked_held_out(run)
    predicted, truth = arrays["predicted"], arrays["truth"]
    visible_px = np.zeros(len(samples), dtype=int)
    masks, loaded = None, None
    for row, sample in enumerate(samples):
        if sample.shard != loaded:
            masks, loaded = load_shard(shards[sample.shard], ["gripper_mask"])["gripper_mask"], sample.shard
        visible_px[row] = int(masks[sample.frames[-1]].sum())
    hidden = visible_px < max_visible_px
    headings = np.bincount(truth[hidden, 3], minlength=len(HEADING_NAMES)) / max(int(hidden.sum()), 1)
    return {"max_visible_px": max_visible_px, "hidden": _state_accuracy(predicted, truth, hidden),
            "visible": _state_accuracy(predicted, truth, ~hidden),
            "hidden_headings_percent": {name: float(100 * share) for name, share in zip(HEADING_NAMES, headings)}}


def row_normalised_confusion(truth: np.ndarray, predicted: np.ndarray, labels: list[int]) -> np.ndarray:
    """The confusion matrix with each true class's row summing to 1; a class with no sample gets a row of
    NaN (drawn "nan"), where scikit-learn's zeros would read as a class never recognised."""
    from sklearn.metrics import confusion_matrix

    matrix = confusion_matrix(truth, predicted, labels=labels, normalize="true")
    matrix[~np.isin(labels, truth)] = np.nan
    return matrix


def plot_confusions(run: Path, out_dir: Path) -> list[Path]:
    """One confusion-matrix PNG per head, over every fold's held-out predictions (row-normalised)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from sklearn.metrics import ConfusionMatrixDisplay

    arrays = held_out_arrays(run)
    predicted, truth = arrays["predicted"], arrays["truth"]
    written = []
    for i, name in enumerate(HEAD_NAMES):
        labels = list(range(NUM_CLASSES[name]))
        matrix = row_normalised_confusion(truth[:, i], predicted[:, i], labels)
        figure, axes = plt.subplots(figsize=(5.5, 5))
        display_labels = CLASS_NAMES.get(name, [str(label) for label in labels])
        ConfusionMatrixDisplay(matrix, display_labels=display_labels).plot(
            ax=axes, cmap="Blues", values_format=".2f", colorbar=False, xticks_rotation=45)
        axes.set_title(f"SA-Net {name}: held-out folds, row-normalised")
        figure.tight_layout()
        path = Path(out_dir) / f"sanet_confusion_{name}.png"
        save_figure_atomic(figure, path)
        written.append(path)
    return written


def robustness(run: Path, test_sets: Sequence[Path], device: str = "cpu",
               calibration_episodes: int = CENTROID_CALIBRATION_EPISODES) -> dict[str, dict[str, dict[str, list[float]]]]:
    """Per test set: each fold model's accuracy (``sanet``) and the centroid baseline's (``centroid``),
    the baseline calibrated on the run's first training episodes."""
    report = read_report(run)
    settings = report["settings"]
    models = [load_model(path, device)[0] for path in fold_model_paths(run)]
    prepared = _prepared_test_sets(Path(settings["data"]), test_sets, settings["seed"])
    results = _centroid_scores(Path(settings["data"]), prepared, calibration_episodes)
    for name, (_, shards, samples, camera) in prepared.items():
        per_fold = []
        for model in tqdm(models, desc=f"scoring {name}", unit="fold model"):
            config = model.config
            stream = ShardStream(shards, samples, 64, config.frame_hw, config.crop_hw, camera, config.use_depth,
                                 detection=settings["ablation"] != "no_detection", shuffle=False)
            per_fold.append(accuracy_percent(*predict_stream(model, stream, device)))
        results[name]["sanet"] = {head: [fold[head] for fold in per_fold] for head in HEAD_NAMES}
    return results


def centroid_robustness(train_data: Path, test_sets: Sequence[Path], seed: int = 0,
                        calibration_episodes: int = CENTROID_CALIBRATION_EPISODES) -> dict[str, dict]:
    """Per test set: its sample and episode counts, how it was recorded and the centroid baseline's accuracy
    (``centroid``), the baseline calibrated on ``train_data``'s first episodes; the samples are those
    :func:`index_samples` draws with ``seed`` (a run's seed: the samples its fold models are scored on)."""
    return _centroid_scores(train_data, _prepared_test_sets(train_data, test_sets, seed), calibration_episodes)


def check_test_set_names(test_sets: Sequence[Path]) -> None:
    """Refuse test sets that share a folder name: their scores are keyed by it, as the report's tables are,
    and would overwrite each other."""
    names = [Path(test_set).name for test_set in test_sets]
    twice = sorted({name for name in names if names.count(name) > 1})
    if twice:
        raise ValueError(f"test sets share a folder name ({', '.join(twice)}: "
                         + ", ".join(str(t) for t in test_sets if Path(t).name in twice)
                         + "): their scores would overwrite each other; give each its own name")


def _prepared_test_sets(train_data: Path, test_sets: Sequence[Path], seed: int
                        ) -> dict[str, tuple[Path, list[Path], list[Sample], Camera]]:
    """Each test set's folder, shards, samples (drawn with ``seed``) and camera, by its folder's name; a set with
    no usable sample, or recorded at another size than ``train_data``, is refused before any scoring."""
    check_test_set_names(test_sets)
    trained_on = dataset_camera(train_data)
    training_seed = dataset_settings(train_data)["seed"]
    training_episodes = episode_seeds(train_data)
    prepared = {}
    for test_set in test_sets:
        shards = list_shards(test_set)
        samples = index_samples(shards, seed)
        if not samples:
            raise ValueError(f"{test_set}: no usable samples (no frame triple with a gap of 2 or more inside one "
                             "action); record it with more --frames")
        camera = dataset_camera(test_set)
        if camera.size_px != trained_on.size_px:
            raise ValueError(f"{test_set} was recorded at {camera.width} x {camera.height}, the training data "
                             f"{train_data} at {trained_on.width} x {trained_on.height}: record it with the same "
                             "--image-size")
        test_episodes = episode_seeds(test_set)
        shared = range(max(test_episodes.start, training_episodes.start), min(test_episodes.stop, training_episodes.stop))
        if shared:
            seeds = f"{shared.start}" if len(shared) == 1 else f"{shared.start}-{shared.stop - 1}"
            raise ValueError(f"{test_set} (--seed {dataset_settings(test_set)['seed']}) holds {len(shared)} of the "
                             f"episodes of {train_data} (--seed {training_seed}): episode seed(s) {seeds}, driven as"
                             " those were (the same motion and labels where the settings match; at most the light or"
                             " a patch differs); record the test set with another --seed")
        prepared[Path(test_set).name] = (Path(test_set), shards, samples, camera)
    return prepared


def _centroid_scores(train_data: Path, prepared: dict[str, tuple[Path, list[Path], list[Sample], Camera]],
                     calibration_episodes: int) -> dict[str, dict]:
    """The centroid baseline, calibrated on ``train_data``'s first episodes, on each prepared test set: its
    sample and episode counts, how it was recorded and the baseline's accuracy (``centroid``)."""
    tracker = CentroidTracker.calibrate(list_shards(train_data)[:calibration_episodes], dataset_camera(train_data))
    results = {}
    for name, (folder, shards, samples, camera) in prepared.items():
        baseline = accuracy_percent(*centroid_predictions(replace(tracker, camera=camera), shards, samples))
        results[name] = {"samples": len(samples), "episodes": len(shards), "recording": dataset_settings(folder),
                         "centroid": {head: [baseline[head]] for head in HEAD_NAMES}}
    return results
