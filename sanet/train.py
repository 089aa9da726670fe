"""``kukapick sanet train``: SA-Net with stratified 5-fold cross-validation and early stopping.

Read top to bottom: index the samples, cut the folds, and for each fold train on the other folds
(less a validation slice for early stopping), keep the best epoch, choose its vote sharpness on the
validation slice (:func:`calibrate_vote_sharpness`), and score the held-out fold.

Folds are stratified by action (the thesis used scikit-learn's stratified folds for the same
reason: long runs of one action) and *grouped by episode*: consecutive frames of one episode are
nearly the same image, and letting them straddle the train/test split would measure memory, not
recognition. The thesis's learning rate (1e-5, batch 128, 26 hours a fold on a GTX 1080) does not fit
a 2-core CPU; Adam at ``lr`` with batch norm trains in minutes here.

Every epoch writes the fold's checkpoint atomically; the same command run again resumes an
interrupted run at the next epoch (finished folds are kept, a half-trained fold continues). Phase I's
inputs are computed once per dataset and sizes into a memory-mapped cache beside the data
(:class:`~kukapick.sanet.inputs.InputCache`), which every fold and epoch reads.
"""

from __future__ import annotations

import json
import math
import time
import warnings
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import asdict, replace
from functools import partial
from pathlib import Path

import numpy as np
import torch
from sklearn.model_selection import StratifiedGroupKFold
from torch import nn
from tqdm import tqdm

from kukapick.io import load_torch_file, read_json, save_atomic, settings_changes, write_json_atomic
from kukapick import machine
from kukapick.sanet.inputs import CachedStream, InputCache, Sample, index_samples, labels_by_head
from kukapick.sanet.labels import HEAD_NAMES, accuracy_by_head
from kukapick.sanet.model import SANet, SANetConfig
from kukapick.envs.camera import Camera
from kukapick.sanet.recording import SANET_CAMERA, camera_dict, camera_from_dict, dataset_camera, episode_seeds, list_shards
from kukapick.sanet.settings import ABLATIONS, APPROACH_AXIS_WEIGHT, PRECISIONS, PRESETS, TCP_HUBER_BETA_CM, TrainPreset


def autocast_dtype(precision: str, device: str) -> torch.dtype | None:
    """What the training step's forward pass computes in under autocast: ``torch.bfloat16``, or None
    for float32 throughout. ``auto`` picks bfloat16 where the device has it natively: a CUDA GPU that
    supports it, or an x86 CPU with AMX or AVX512-BF16 (as ``/proc/cpuinfo`` lists them); elsewhere
    bfloat16 is emulated and slower than float32 (a compiled quick-preset step on an AVX-512 Xeon without
    it took 559 against 295 ms, on an AMD EPYC with AVX2 2866 against 274:
    ``benchmarks/sanet_train_step.py``). The vote branch tallies in float32 either way."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if precision != "auto":
        return torch.bfloat16 if precision == "bf16" else None
    kind = torch.device(device).type
    if kind == "cuda":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else None
    if kind == "cpu":
        return torch.bfloat16 if machine.cpu_has_bf16() else None
    return None


def sanet_loss(outputs: dict[str, torch.Tensor], labels: torch.Tensor, targets: torch.Tensor,
               relative_mean: torch.Tensor, relative_std: torch.Tensor,
               approach_axis_weight: float = APPROACH_AXIS_WEIGHT,
               tcp_huber_beta_cm: float = TCP_HUBER_BETA_CM) -> torch.Tensor:
    """Sum of the five heads' cross-entropies, the approach axis's MSE times ``approach_axis_weight``,
    the intercept branch's MSE on standardised metres and the vote branch's Huber loss on the TCP in
    centimetres (linear beyond ``tcp_huber_beta_cm``, so a few far-off votes do not swamp the rest);
    ``targets (B, TARGET_SIZE)`` as :class:`~kukapick.sanet.inputs.ShardStream` yields them."""
    classes = labels_by_head(labels)
    loss = sum(nn.functional.cross_entropy(outputs[name], classes[name]) for name in HEAD_NAMES)
    loss = loss + approach_axis_weight * nn.functional.mse_loss(outputs["approach_axis"], targets[:, 3:6])
    if "relative_xyz" in outputs:
        loss = loss + nn.functional.mse_loss(outputs["relative_xyz"], (targets[:, :3] - relative_mean) / relative_std)
    if "tcp_m" in outputs:
        loss = loss + nn.functional.smooth_l1_loss(outputs["tcp_m"] * 100, targets[:, 6:] * 100, beta=tcp_huber_beta_cm)
    return loss


def forward_training_loss(model: SANet, inputs: Sequence[torch.Tensor], labels: torch.Tensor, targets: torch.Tensor,
                          relative_mean: torch.Tensor, relative_std: torch.Tensor, settings: TrainPreset,
                          compute_dtype: torch.dtype | None) -> torch.Tensor:
    """One training batch's forward pass, under autocast to ``compute_dtype`` (None: float32), and its
    :func:`sanet_loss`."""
    with torch.autocast(labels.device.type, dtype=compute_dtype, enabled=compute_dtype is not None):
        outputs = model(*inputs)
    return sanet_loss(outputs, labels, targets, relative_mean, relative_std, settings.approach_axis_weight,
                      settings.tcp_huber_beta_cm)


def training_step(training_loss: Callable[..., torch.Tensor], model: SANet, optimiser: torch.optim.Optimizer,
                  batch: Sequence[torch.Tensor], relative_mean: torch.Tensor, relative_std: torch.Tensor,
                  settings: TrainPreset, compute_dtype: torch.dtype | None) -> torch.Tensor:
    """One optimiser step on a stream's ``batch`` (on the model's device) with ``training_loss``
    (:func:`forward_training_loss` or :func:`compiled_training_loss`'s); returns the loss."""
    *inputs, labels, targets = batch
    loss = training_loss(model, inputs, labels, targets, relative_mean, relative_std, settings, compute_dtype)
    optimiser.zero_grad()
    loss.backward()
    optimiser.step()
    return loss


def compiled_training_loss() -> Callable[..., torch.Tensor]:
    """:func:`forward_training_loss` through ``torch.compile`` (inductor): fused element-wise kernels
    (batch norm, ReLU, the ConvLSTM gates). On a 2-core CPU with bfloat16 instructions, in bfloat16, a
    quick-preset epoch's steps over 3000 episodes took 45 s against 70 s eager (78 against 122 ms a step,
    the batches' loading aside); on two without them, in float32, 295 against 358 ms (an AVX-512 Xeon) and
    274 against 296 ms (an AMD EPYC, AVX2) a step, the batch's read included
    (``benchmarks/sanet_train_step.py``, the variants timed in turns). The first call compiles: 40 s to
    90 s the first time on a machine, seconds once inductor's cache in the temp folder holds it
    (training's stream keeps one batch shape, so it compiles once). Where compiling fails (no C++
    compiler, say), it warns and the step runs eagerly."""
    compiled = torch.compile(forward_training_loss)
    step = None

    def loss(*args) -> torch.Tensor:
        nonlocal step
        if step is not None:
            return step(*args)
        try:
            value = compiled(*args)
        except Exception as error:  # noqa: BLE001 - any compiler failure; the eager step raises real errors itself
            warnings.warn(f"torch.compile failed ({type(error).__name__}: {error}); training without it "
                          "(--no-compile skips the attempt)", RuntimeWarning, stacklevel=2)
            step = forward_training_loss
            return step(*args)
        step = compiled
        return value

    return loss


def predict_arrays(model: SANet, stream: Iterable, device: str) -> dict[str, np.ndarray]:
    """One pass over a :class:`~kukapick.sanet.inputs.ShardStream` or
    :class:`~kukapick.sanet.inputs.CachedStream`: ``predicted`` and ``truth`` labels ``(N, 5)`` in
    :data:`HEAD_NAMES` order and, with the vote branch, ``tcp_m`` and ``true_tcp_m`` ``(N, 3)`` (world m)."""
    model.eval()
    columns: dict[str, list[np.ndarray]] = {}
    with torch.no_grad():
        for *inputs, labels, targets in stream:
            outputs = model(*(tensor.to(device) for tensor in inputs))
            parts = {"predicted": _predicted_labels(outputs), "truth": labels.numpy()}
            if "tcp_m" in outputs:
                parts |= {"tcp_m": outputs["tcp_m"].cpu().numpy(), "true_tcp_m": targets[:, 6:].numpy()}
            for name, values in parts.items():
                columns.setdefault(name, []).append(values)
    return {name: np.concatenate(values) for name, values in columns.items()}


def predict_stream(model: SANet, stream: Iterable, device: str) -> tuple[np.ndarray, np.ndarray]:
    """Predicted and true labels ``(N, 5)`` over a stream (:func:`predict_arrays`)."""
    arrays = predict_arrays(model, stream, device)
    return arrays["predicted"], arrays["truth"]


def _predicted_labels(outputs: dict[str, torch.Tensor]) -> np.ndarray:
    return torch.stack([outputs[name].argmax(1) for name in HEAD_NAMES], 1).cpu().numpy()


def save_checkpoint(path: Path, model: SANet, extra: dict) -> None:
    """Atomic ``torch.save`` of the weights, the config and plain-data extras (weights_only-safe)."""
    checkpoint = {"state_dict": model.state_dict(), "config": model.config.to_dict(), **extra}
    save_atomic(lambda temporary: torch.save(checkpoint, temporary), path)


def load_model(path: Path, device: str = "cpu") -> tuple[SANet, dict]:
    """A saved SA-Net and its checkpoint dict (``torch.load(weights_only=True)``)."""
    path = Path(path)
    if path.is_dir():
        raise FileNotFoundError(f"{path} is a folder, not an SA-Net checkpoint: give a fold's model, e.g. "
                                f"{path / 'fold_0' / 'model.pt'}")
    if not path.is_file():
        raise FileNotFoundError(f"SA-Net checkpoint not found: {path}")
    checkpoint = load_torch_file(path, "an SA-Net checkpoint", device)
    try:
        config = saved_config(checkpoint["config"])
        model = SANet(config).to(device)
        model.load_state_dict(checkpoint["state_dict"])
    except (KeyError, TypeError, RuntimeError, ValueError) as error:
        raise ValueError(f"{path} is not an SA-Net checkpoint: {error}") from error
    model.eval()
    return model, checkpoint


def saved_config(saved: dict) -> SANetConfig:
    """The :class:`SANetConfig` a checkpoint's ``config`` dict describes, those of older designs included."""
    # Checkpoints saved before the vote branch (its heading context) existed lack the switch: they
    # were without it; those saved before the starting sharpness and the vote branch's width and
    # dilations were settings started at 4 and had 32 channels, dilated 2 and 4. Those saved while
    # the dense vote loss existed name it: a training-only switch, no weights of its own. Those saved
    # before ``detection`` was recorded read as with it: a ``no_detection`` run's settings.json says
    # otherwise, and the commands that score runs take it from there. Those saved before
    # ``depth_free_box`` fed the box branch every number, RGB only or not.
    fields = {"detection": True, "point_votes": False, "vote_heading": False, "vote_sharpness": 4.0,
              "vote_channels": 32, "vote_dilations": (2, 4), "depth_free_box": False, **saved}
    fields.pop("dense_votes", None)
    return SANetConfig(**lists_as_tuples(fields))


def _check_design(path: Path, checkpoint: dict, config: SANetConfig) -> None:
    """Refuse a fold file of another network than ``config``'s (a run begun before a design change, e.g.
    ``--ablation rgb_only``'s depth-free box branch): it would not load, or mix two designs in one report."""
    try:
        saved = saved_config(checkpoint["config"])
    except (KeyError, TypeError, ValueError) as error:
        raise ValueError(f"{path} is not an SA-Net checkpoint: {error}") from None
    # depth_free_box counts only where it changes the box branch (RGB only): older runs' files lack it
    names = [name for name in config.to_dict() if name != "depth_free_box"] + ["box_geometry_size"]
    changes = [f"{name}: {getattr(saved, name)!r} -> {getattr(config, name)!r}" for name in names
               if getattr(saved, name) != getattr(config, name)]
    if changes:
        raise ValueError(f"{path} was trained with another network ({'; '.join(changes)}): choose another --out")


def lists_as_tuples(fields: dict) -> dict:
    """A dataclass's fields read back from JSON or a checkpoint, its sizes (lists there) tuples again."""
    return {key: tuple(value) if isinstance(value, list) else value for key, value in fields.items()}


def checkpoint_camera(checkpoint: dict) -> Camera:
    """The camera that rendered a checkpoint's training data (its pose and image size); checkpoints
    saved before it was recorded in them were all trained on :data:`SANET_CAMERA`'s frames."""
    return camera_from_dict(checkpoint["camera"]) if "camera" in checkpoint else SANET_CAMERA


def fold_seed(seed: int, fold: int) -> int:
    """The seed of a fold's initial weights and of its training samples' order and augmentation."""
    return seed * 1000 + fold


def fold_splits(samples: Sequence[Sample], folds: int, seed: int, validation_fraction: float
                ) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Each fold's ``(fit, validation, test)`` sample rows: stratified by action and grouped by episode
    (see the module doc), the validation slice a ``validation_fraction`` of the training episodes
    drawn from ``[seed, fold]``. Training and :func:`calibrate_run` cut the same folds from it."""
    actions = np.array([sample.labels[4] for sample in samples])
    groups = np.array([sample.shard for sample in samples])
    splitter = StratifiedGroupKFold(n_splits=folds, shuffle=True, random_state=seed)
    for fold, (train_index, test_index) in enumerate(splitter.split(np.zeros(len(samples)), actions, groups)):
        train_groups = np.unique(groups[train_index])
        if len(train_groups) < 2:  # the splitter balances actions, not episodes: a fold can keep only one
            raise ValueError(f"fold {fold + 1} of {folds} keeps {len(train_groups)} training episode(s), too few to "
                             "fit on one and validate on another: record more with `kukapick sanet dataset --episodes N`")
        validation_groups = np.random.default_rng([seed, fold]).choice(
            train_groups, max(1, int(len(train_groups) * validation_fraction)), replace=False)
        is_validation = np.isin(groups[train_index], validation_groups)
        yield train_index[~is_validation], train_index[is_validation], test_index


#: The vote logits' sharpness per axis is chosen after training among these and the trained value
#: (:func:`calibrate_vote_sharpness`).
SHARPNESS_CANDIDATES = (4.0, 8.0, 16.0, 32.0, 64.0)


def calibrate_vote_sharpness(model: SANet, validation: Iterable, device: str) -> dict:
    """Set the vote branch's cell-logit sharpness, per axis, to the value that scores best on the
    ``validation`` stream among the trained one and :data:`SHARPNESS_CANDIDATES` (ties keep the trained
    one), and return the choice: ``trained_sharpness`` and ``sharpness`` (X, Y, Z), ``candidates`` and
    ``validation_accuracy`` per axis (one per candidate, the trained value first).

    The learned sharpness barely moves from where it starts in a run's few thousand steps
    (:class:`~kukapick.sanet.model.PointVotes`), and starting it higher trains a worse net, so it is
    chosen once the weights are fixed. The heads' residual logits do not depend on it: one pass suffices.
    """
    votes = model.point_votes
    residual: dict[str, list[torch.Tensor]] = {name: [] for name in ("x", "y", "z")}
    tcp, truth = [], []
    model.eval()
    with torch.no_grad():
        for *inputs, labels, _ in validation:
            outputs = model(*(tensor.to(device) for tensor in inputs))
            voted = votes.cell_logits(outputs["tcp_m"])
            for name, parts in residual.items():
                parts.append(outputs[name] - voted[name])
            tcp.append(outputs["tcp_m"])
            truth.append(labels[:, :3].to(device))
        tcp_m, cells = torch.cat(tcp), torch.cat(truth)
        trained = votes.sharpness.detach().cpu().tolist()
        chosen, scores = [], {}
        for axis, name in enumerate(residual):
            candidates = [trained[axis], *SHARPNESS_CANDIDATES]
            accuracy = []
            for sharpness in candidates:
                votes.sharpness[axis] = sharpness
                logits = torch.cat(residual[name]) + votes.cell_logits(tcp_m)[name]
                accuracy.append(float((logits.argmax(1) == cells[:, axis]).float().mean()))
            chosen.append(candidates[int(np.argmax(accuracy))])
            votes.sharpness[axis] = chosen[-1]
            scores[name] = accuracy
    return {"trained_sharpness": trained, "sharpness": chosen, "candidates": list(SHARPNESS_CANDIDATES),
            "validation_accuracy": scores}


def score_fold(fold_dir: Path, validation: Iterable, test: Iterable, device: str) -> dict:
    """Score a trained fold's ``model.pt`` on its held-out ``test`` stream: ``accuracy`` per head, and
    with the vote branch its sharpness calibrated on ``validation`` first (saved back into model.pt),
    ``accuracy_as_trained`` and ``vote_calibration``. Writes ``test_predictions.npz``. Scoring twice
    gives the same result: a calibrated model.pt is scored as trained from the sharpness it records."""
    model, checkpoint = load_model(fold_dir / "model.pt", device)
    scores = {}
    if model.config.point_votes:
        if "vote_calibration" in checkpoint:
            with torch.no_grad():
                model.point_votes.sharpness[:] = torch.tensor(checkpoint["vote_calibration"]["trained_sharpness"],
                                                              device=device)
        scores["accuracy_as_trained"] = accuracy_by_head(*predict_stream(model, test, device))
        scores["vote_calibration"] = calibrate_vote_sharpness(model, validation, device)
        extra = {key: value for key, value in checkpoint.items() if key not in ("state_dict", "config")}
        save_checkpoint(fold_dir / "model.pt", model, extra | {"vote_calibration": scores["vote_calibration"]})
    arrays = predict_arrays(model, test, device)  # labels and, with the vote branch, the voted TCP
    save_atomic(lambda temporary: np.savez_compressed(temporary, **arrays), fold_dir / "test_predictions.npz")
    return scores | {"accuracy": accuracy_by_head(arrays["predicted"], arrays["truth"])}


#: What ``sanet train`` records in ``report.json`` about its own commands beside the folds' summary
#: (:func:`train_sanet`); :func:`calibrate_run` keeps them.
RUN_METADATA_KEYS = ("wall_seconds", "commands", "untimed_folds", "untimed_commands", "torch_threads", "cpu",
                     "compiled_step", "kept_freed_memory", "fold_seeds", "input_cache")


def read_report(run: Path) -> dict:
    """A trained run's ``report.json`` (what ``sanet train`` wrote there)."""
    path = Path(run) / "report.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: train first with `kukapick sanet train --out {run}`")
    return read_json(path)


def calibrate_run(run: Path, device: str = "cpu") -> dict:
    """Calibrate the vote sharpness of a run trained before :func:`train_sanet` did (``kukapick sanet
    calibrate``): every finished fold whose result lacks ``vote_calibration`` is scored again by
    :func:`score_fold` on the same folds (its ``accuracy_as_trained`` is what the run scored), and the run's
    report is summarised again; its ``wall_seconds`` (the training's) stay, ``calibration_seconds``
    says what this took. Runs without the vote branch, or calibrated already, are left as they are.
    Returns the report."""
    started = time.perf_counter()
    run = Path(run)
    report_path = run / "report.json"
    previous = read_report(run)
    run_settings = previous["settings"]
    settings = TrainPreset(**lists_as_tuples(run_settings["train"]))
    data = Path(run_settings["data"])
    shards = list_shards(data)
    samples = index_samples(shards, run_settings["seed"])
    cache = None
    fold_results = []
    for fold, (_, validation_index, test_index) in enumerate(
            fold_splits(samples, run_settings["folds"], run_settings["seed"], settings.validation_fraction)):
        result_path = run / f"fold_{fold}" / "result.json"
        if not result_path.is_file():
            break
        result = read_json(result_path)
        fold_results.append(result)
        if "vote_calibration" in result:
            continue
        config = load_model(result_path.parent / "model.pt")[0].config
        if not config.point_votes:
            continue
        if result["test_samples"] != len(test_index):
            raise ValueError(f"{data} no longer holds {run}'s samples: fold {fold + 1} had {result['test_samples']} "
                             f"held-out samples, now {len(test_index)}")
        if cache is None:
            cache = InputCache.build(data, shards, samples, settings.frame_hw, settings.crop_hw,
                                     detection=run_settings["ablation"] != "no_detection")
        streams = [CachedStream(cache, rows, settings.batch_size, config.use_depth, shuffle=False)
                   for rows in (validation_index, test_index)]
        scores = score_fold(result_path.parent, *streams, device)
        result |= scores
        write_json_atomic(result_path, result)
        print(f"{run} fold {fold + 1}: vote sharpness {scores['vote_calibration']['sharpness']}; held-out "
              + ", ".join(f"{name} {result['accuracy_as_trained'][name]:.3f} -> {result['accuracy'][name]:.3f}"
                          for name in ("x", "y", "z")))
    if cache is None:  # no fold needed it
        return previous
    report = summarise_folds(fold_results, run_settings, previous["samples"], previous["episodes"])
    report |= {key: previous[key] for key in RUN_METADATA_KEYS if key in previous}
    report["calibration_seconds"] = previous.get("calibration_seconds", 0.0) + time.perf_counter() - started
    write_json_atomic(report_path, report)
    return report


def train_sanet(data: Path, out: Path, folds: int = 5, preset: str = "quick", ablation: str = "none",
                seed: int = 0, device: str = "cpu", max_epochs: int | None = None,
                only_folds: int | None = None, precision: str = "auto", occlusion_fraction: float | None = None,
                lr: float | None = None, compile_step: bool = True, keep_freed_memory: bool = True,
                frame_hw: tuple[int, int] | None = None) -> dict:
    """Cross-validated training; writes ``out/settings.json``, ``out/fold_k/{model.pt,result.json,
    test_predictions.npz}`` (and ``checkpoint.pt`` while a fold trains) and ``out/report.json``, and
    returns the report. ``only_folds`` trains the first folds only (the ablations, where time is short);
    the report says how many ran. ``precision``: see
    :func:`autocast_dtype` (validation and scoring run in float32). ``max_epochs``,
    ``occlusion_fraction``, ``lr`` (Adam's learning rate) and ``frame_hw`` (the masked frame's height and
    width, px) override the preset's. ``compile_step``:
    the training step's forward pass and loss through :func:`compiled_training_loss`. ``keep_freed_memory``:
    this process's malloc keeps the steps' freed activations for reuse from here on
    (:func:`kukapick.machine.keep_freed_memory`); the report says whether it took effect."""
    if ablation not in ABLATIONS:
        raise ValueError(f"ablation must be one of {ABLATIONS}, got {ablation!r}")
    if preset not in PRESETS:
        raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {preset!r}")
    if folds < 2:
        raise ValueError(f"folds must be at least 2, got {folds}")
    overrides = {name: value for name, value in (("max_epochs", max_epochs), ("occlusion_fraction", occlusion_fraction),
                                                 ("lr", lr), ("frame_hw", frame_hw)) if value is not None}
    settings = replace(PRESETS[preset], **overrides)
    if not 0.0 <= settings.occlusion_fraction <= 1.0:
        raise ValueError(f"occlusion_fraction must lie in [0, 1], got {settings.occlusion_fraction}")
    if not (settings.lr > 0 and math.isfinite(settings.lr)):
        raise ValueError(f"lr must be positive and finite, got {settings.lr}")
    if settings.max_epochs < 1:
        raise ValueError(f"max_epochs must be at least 1, got {settings.max_epochs}")
    if only_folds is not None and not 1 <= only_folds <= folds:
        raise ValueError(f"only_folds must lie in [1, folds={folds}], got {only_folds}")
    if not 0 <= seed < 2**32:  # scikit-learn's splitter takes no larger seed
        raise ValueError(f"seed must lie in [0, 2**32 - 1], got {seed}")
    config = SANetConfig.for_ablation(ablation, **settings.model_sizes())
    try:
        SANet(config)  # milliseconds, where a frame too small for the bottom stream would fail after the input cache
    except (RuntimeError, ValueError) as error:
        height, width = settings.frame_hw
        raise ValueError(f"--frame-size {width}x{height} is too small for the bottom stream's convolutions and pools"
                         f" ({error})") from None
    compute_dtype = autocast_dtype(precision, device)
    out = Path(out)
    started_run = time.perf_counter()
    kept_freed_memory = keep_freed_memory and machine.keep_freed_memory()

    # 1. samples and folds, read before anything is written (a wrong --data leaves --out as it was)
    shards = list_shards(data)
    data_camera = camera_dict(dataset_camera(data))  # saved with the weights: the observer renders as the data did
    # also saved with the weights: `sanet observe` refuses the training episodes wherever the model goes
    training_episodes = episode_seeds(data)
    samples = index_samples(shards, seed)
    episodes = len({sample.shard for sample in samples})
    if episodes < folds + 1:  # each fold holds out whole episodes and validates on another
        remedy = "more with `kukapick sanet dataset --episodes N`" if samples else \
            "longer episodes (`--frames`): a sample is three frames inside one action"
        raise ValueError(f"{data}: {episodes} episode(s) with usable samples, too few for {folds} folds (at least "
                         f"{folds + 1}): record {remedy}")
    try:
        splits = list(fold_splits(samples, folds, seed, settings.validation_fraction))
    except ValueError as error:
        raise ValueError(f"{data}: {error}") from None
    run_settings = json.loads(json.dumps({"data": str(Path(data).resolve()), "folds": folds, "preset": preset,
                                          "ablation": ablation, "seed": seed, "train": asdict(settings),
                                          "precision": "fp32" if compute_dtype is None else "bf16"}))
    settings_path = out / "settings.json"
    if settings_path.exists() and (changes := settings_changes(read_json(settings_path), run_settings)):
        raise FileExistsError(f"{out} holds a run with other settings ({settings_path}: {'; '.join(changes)});"
                              " choose another --out")
    write_json_atomic(settings_path, run_settings)
    report_path = out / "report.json"  # a resumed run's earlier commands, read before this one rewrites it
    earlier_report = read_json(report_path) if report_path.is_file() else None
    # A command stopped before its report (killed, or failed) leaves this marker, and its wall clock is
    # lost: the next command counts it, so that the run's wall_seconds is known to be a lower bound.
    running_path = out / "command_running.json"
    stopped_commands = read_json(running_path)["stopped_before"] + 1 if running_path.is_file() else 0
    write_json_atomic(running_path, {"stopped_before": stopped_commands})
    build_cache = partial(InputCache.build, data, shards, samples, settings.frame_hw, settings.crop_hw,
                          detection=config.detection)
    cache = build_cache()
    occluded = build_cache(occluded=True) if settings.occlusion_fraction > 0 else None
    caches = [cache] if occluded is None else [cache, occluded]
    cache_build_seconds = sum(built.meta["build_seconds"] for built in caches if built.built)
    fold_results, resumed_folds = [], 0
    for fold, (fit_index, validation_index, test_index) in enumerate(splits):
        fold_dir = out / f"fold_{fold}"
        result_path = fold_dir / "result.json"
        if only_folds is not None and fold >= only_folds and not result_path.exists():
            break  # folds beyond only_folds that an earlier command finished stay in the report
        split = {"train_samples": len(fit_index), "validation_samples": len(validation_index),
                 "test_samples": len(test_index)}
        if result_path.exists():
            result = read_json(result_path)
            _check_split(result_path, {key: result[key] for key in split if key in result}, split, data)
            _check_design(fold_dir / "model.pt", load_torch_file(fold_dir / "model.pt", "an SA-Net checkpoint"), config)
            fold_results.append(result)
            resumed_folds += 1
            continue

        # 2. the fit and validation (early stopping, calibration) slices of the training episodes
        relative = cache.targets[fit_index, :3]
        relative_mean = torch.tensor(relative.mean(0), dtype=torch.float32)
        relative_std = torch.tensor(relative.std(0) + 1e-6, dtype=torch.float32)
        fit = CachedStream(cache, fit_index, settings.batch_size, config.use_depth, seed=fold_seed(seed, fold),
                           brightness_range=settings.brightness_range, occluded=occluded,
                           occlusion_fraction=settings.occlusion_fraction, drop_last=True)
        validation = CachedStream(cache, validation_index, settings.batch_size, config.use_depth, shuffle=False)

        # 3. model, optimiser, and the epoch checkpoint to resume from. The initial weights come from the
        # fold's own seed, so that a resumed run's folds start where an uninterrupted run's did.
        # Channels-last convolutions (the input tensors follow the weights): a training step about 15 %
        # faster on this CPU, most of it in the bottom stream's first convolution and pool; the quick
        # preset's 5-fold epochs 6 % faster (31.1 against 33.1 minutes).
        torch.manual_seed(fold_seed(seed, fold))
        model = SANet(config).to(device, memory_format=torch.channels_last)
        training_loss = compiled_training_loss() if compile_step else forward_training_loss
        optimiser = torch.optim.Adam(model.parameters(), lr=settings.lr)
        scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, T_max=settings.max_epochs)
        state = {"epoch": 0, "best_loss": float("inf"), "best_epoch": -1, "history": [], "seconds": 0.0, "split": split}
        checkpoint_path = fold_dir / "checkpoint.pt"
        if checkpoint_path.exists():
            checkpoint = load_torch_file(checkpoint_path, "an SA-Net fold checkpoint; delete it to train the fold"
                                         " afresh", device)
            _check_split(checkpoint_path, checkpoint["state"].get("split", {}), split, data)
            _check_design(checkpoint_path, checkpoint, config)
            model.load_state_dict(checkpoint["state_dict"])
            optimiser.load_state_dict(checkpoint["optimiser"])
            scheduler.load_state_dict(checkpoint["scheduler"])
            state = checkpoint["state"]
            fit.epoch = state["epoch"]

        # 4. epochs with early stopping on the validation loss
        while state["epoch"] < settings.max_epochs and state["epoch"] - state["best_epoch"] < settings.patience:
            started = time.perf_counter()
            model.train()
            bar = tqdm(fit, total=len(fit), desc=f"fold {fold + 1}/{folds} epoch {state['epoch'] + 1}", unit="batch")
            for batch in bar:
                loss = training_step(training_loss, model, optimiser, [tensor.to(device) for tensor in batch],
                                     relative_mean.to(device), relative_std.to(device), settings, compute_dtype)
                bar.set_postfix(loss=f"{loss.item():.3f}")
            scheduler.step()
            validation_loss, predicted, truth = _validate(model, validation, device, relative_mean, relative_std,
                                                          settings.approach_axis_weight, settings.tcp_huber_beta_cm)
            if not math.isfinite(validation_loss):
                kept = f"; {checkpoint_path} holds the epoch before" if checkpoint_path.exists() else ""
                raise ValueError(f"fold {fold + 1} epoch {state['epoch'] + 1}: the validation loss is "
                                 f"{validation_loss} (training diverged; a lower --lr may help){kept}")
            accuracy = accuracy_by_head(predicted, truth)
            state["epoch"] += 1
            state["seconds"] += time.perf_counter() - started
            state["history"].append({"epoch": state["epoch"], "validation_loss": validation_loss,
                                     "validation_accuracy": accuracy})
            print(f"fold {fold + 1} ({fold_dir.name}) epoch {state['epoch']}: validation loss {validation_loss:.4f}, "
                  "validation accuracy (%) " + ", ".join(f"{name} {100 * value:.1f}" for name, value in accuracy.items()))
            extra = {"relative_mean": relative_mean, "relative_std": relative_std, "camera": data_camera,
                     "episode_seeds": [training_episodes.start, training_episodes.stop]}
            if validation_loss < state["best_loss"]:
                state["best_loss"], state["best_epoch"] = validation_loss, state["epoch"]
                save_checkpoint(fold_dir / "model.pt", model, extra)
            save_checkpoint(checkpoint_path, model, {**extra, "optimiser": optimiser.state_dict(),
                                                     "scheduler": scheduler.state_dict(), "state": state})

        # 5. the best epoch's weights, their vote sharpness chosen on the validation slice, score the held-out fold
        test = CachedStream(cache, test_index, settings.batch_size, config.use_depth, shuffle=False)
        result = {
            "fold": fold, **split, "test_episodes": len({samples[row].shard for row in test_index}),
            "best_epoch": state["best_epoch"], "epochs": state["epoch"], "train_seconds": state["seconds"],
            "history": state["history"], **score_fold(fold_dir, validation, test, device),
        }
        write_json_atomic(result_path, result)
        checkpoint_path.unlink(missing_ok=True)  # model.pt holds the weights that count
        fold_results.append(result)

    report = summarise_folds(fold_results, run_settings, len(samples), len(shards))
    # Wall clock: indexing, the input cache, every epoch and the held-out scoring, over the commands that
    # trained the folds (a resumed run's earlier ones from the report they left).
    report |= _commands_timed(earlier_report, resumed_folds, len(fold_results) - resumed_folds,
                              time.perf_counter() - started_run, cache_build_seconds)
    untimed_commands = (earlier_report or {}).get("untimed_commands", 0) + stopped_commands
    if untimed_commands:
        report["untimed_commands"] = untimed_commands
    report["torch_threads"] = torch.get_num_threads()
    report["cpu"] = machine.cpu_model()  # the times above are this CPU's (kukapick.machine)
    report["fold_seeds"] = [fold_seed(seed, fold) for fold in range(len(fold_results))]  # each fold's initial weights
    report["compiled_step"] = compile_step
    report["kept_freed_memory"] = kept_freed_memory
    # phase I's inputs (with --occlusion-fraction also their occluded copy): their size and, where their
    # meta.json recorded it, their build's time and CPU (built by this run or found built: `commands` says)
    report["input_cache"] = {"folders": [built.folder.name for built in caches], "samples": len(cache),
                             "bytes": sum(built.size_bytes() for built in caches)}
    if all("build_seconds" in built.meta for built in caches):
        report["input_cache"] |= {"build_seconds": sum(built.meta["build_seconds"] for built in caches),
                                  "cpu": cache.meta["cpu"]}
    write_json_atomic(report_path, report)
    running_path.unlink()
    return report


def _commands_timed(earlier_report: dict | None, resumed_folds: int, trained_folds: int,
                    wall_seconds: float, cache_build_seconds: float) -> dict:
    """A report's ``wall_seconds`` (s) and ``commands`` (each ``sanet train`` command that trained folds of
    the run: ``folds_trained``, ``wall_seconds``, and ``cache_build_seconds``, the part of it spent building
    the input cache, 0 where it found the cache built), this one's last. A resumed run adds the commands its
    earlier report lists (one from before reports listed them counts as one command); where they do not
    account for exactly the folds found finished (an earlier command was killed after a fold, or a fold was
    trained again), their times are left out and ``untimed_folds`` says how many folds that leaves (the
    earlier report's own untimed folds carried over)."""
    earlier: list[dict] = []
    earlier_untimed = 0
    if resumed_folds and earlier_report is not None:
        earlier = earlier_report.get("commands") or ([{"folds_trained": earlier_report["folds_run"],
                                                       "wall_seconds": earlier_report["wall_seconds"]}]
                                                     if "wall_seconds" in earlier_report else [])
        earlier_untimed = earlier_report.get("untimed_folds", 0)
    if sum(command["folds_trained"] for command in earlier) + earlier_untimed != resumed_folds:
        earlier = []
    if trained_folds == 0 and earlier:  # nothing trained: opening the cache again adds no training time
        commands = earlier
    else:
        commands = [*earlier, {"folds_trained": trained_folds, "wall_seconds": wall_seconds,
                               "cache_build_seconds": cache_build_seconds}]
    timed = {"wall_seconds": float(sum(command["wall_seconds"] for command in commands)), "commands": commands}
    untimed = resumed_folds - sum(command["folds_trained"] for command in earlier)
    return timed | ({"untimed_folds": untimed} if untimed else {})


def _check_split(path: Path, recorded: dict[str, int], split: dict[str, int], data: Path) -> None:
    """Refuse a finished fold or a checkpoint whose fit, validation and held-out sizes (``recorded``;
    those it holds: older ones hold fewer, or none) are not ``split``'s: a dataset that grew or shrank
    since would mix two splits (one fold's test episodes in another's training) in one report."""
    if recorded != {key: split[key] for key in recorded}:
        raise FileExistsError(f"{path} was trained on another split of {data} ({recorded}, now {split}): "
                              "the dataset changed since; choose another --out")


def summarise_folds(fold_results: list[dict], run_settings: dict, samples: int, episodes: int) -> dict:
    """Per-fold and mean +- SD accuracy (percent) per head, and with the vote branch also before its
    sharpness was calibrated (``per_fold_accuracy_as_trained_percent``)."""
    table = {name: [100 * result["accuracy"][name] for result in fold_results] for name in HEAD_NAMES}
    report = {
        "settings": run_settings, "samples": samples, "episodes": episodes, "folds_run": len(fold_results),
        "per_fold_accuracy_percent": table,
        "mean_accuracy_percent": {name: float(np.mean(values)) for name, values in table.items()},
        "sd_accuracy_percent": {name: float(np.std(values, ddof=1)) if len(values) > 1 else 0.0
                                for name, values in table.items()},
        "train_seconds": float(sum(result["train_seconds"] for result in fold_results)),
    }
    if fold_results and all("accuracy_as_trained" in result for result in fold_results):
        report["per_fold_accuracy_as_trained_percent"] = {
            name: [100 * result["accuracy_as_trained"][name] for result in fold_results] for name in HEAD_NAMES}
        report["vote_sharpness_per_fold"] = [result["vote_calibration"]["sharpness"] for result in fold_results]
    return report


def _validate(model: SANet, stream: Iterable, device: str, mean: torch.Tensor, std: torch.Tensor,
              approach_axis_weight: float, tcp_huber_beta_cm: float) -> tuple[float, np.ndarray, np.ndarray]:
    """Mean loss, predicted and true labels over a stream, in one pass."""
    model.eval()
    total, count, predicted, truth = 0.0, 0, [], []
    with torch.no_grad():
        for *inputs, labels, targets in stream:
            outputs = model(*(tensor.to(device) for tensor in inputs))
            loss = sanet_loss(outputs, labels.to(device), targets.to(device), mean.to(device), std.to(device),
                              approach_axis_weight, tcp_huber_beta_cm)
            total += loss.item() * len(labels)
            count += len(labels)
            predicted.append(_predicted_labels(outputs))
            truth.append(labels.numpy())
    return total / max(count, 1), np.concatenate(predicted), np.concatenate(truth)
