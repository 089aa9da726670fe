"""Fine-tune a Faster R-CNN on LabelImg folders (``kukapick detector train``), top to bottom.

Data: ``DATA/train`` and ``DATA/val`` (or ``--val``), each a LabelImg folder. Augmentations for the
sim: colour jitter and horizontal flips (boxes flipped with the image). SGD with momentum, linear
warm-up then cosine decay, a progress bar with the losses, validation mAP each epoch *in eval mode*,
the best epoch kept as ``model.pth`` + ``model.json``, ``last.pth`` (weights, optimiser, scheduler,
epoch, random generators, the model's config and weights source, epochs and batch size) for ``--resume``,
first written before epoch 1 so that a run stopped at any point can resume; all written atomically. A
resumed run rebuilds the model it saved, refuses a command whose model settings differ from it, keeps
its epochs, batch size and learning rate unless given others (and prints those that change), and goes
on with the data order, augmentations and (on the CPU) box sampling an uninterrupted run would have drawn.
"""

from __future__ import annotations

import math
import random
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset
from tqdm import tqdm

from kukapick.detection.dataset import Sample, collect_classes, load_samples, names_differing_in_case, read_rgb
from kukapick.detection.evaluate import compute_map
from kukapick.detection.model import Detector, DetectorConfig, build_model, initial_model, save_model
from kukapick.detection.presets import PRESETS
from kukapick.io import load_torch_file, save_atomic, settings_changes, write_json_atomic


@dataclass
class DetectorTrainSettings:
    data_dir: Path
    out_dir: Path
    classes: list[str] | None = None
    backbone: str = "resnet50"
    weights: str = "none"
    #: None: ``preset``'s (else 10) for a new run, the run's own on --resume (as ``batch_size``; a value given
    #: then takes over). A ``last.pth`` from before it recorded them resumes with ``preset``'s.
    epochs: int | None = None
    #: None: ``preset``'s (else 2) for a new run, the run's own on --resume.
    batch_size: int | None = None
    #: A name in :data:`kukapick.detection.presets.PRESETS`: where ``epochs`` and ``batch_size`` default to.
    preset: str | None = None
    #: None: 0.01 for a new run, the run's own rate on --resume (a rate given then takes over).
    learning_rate: float | None = None
    min_size: int = 480
    max_size: int = 640
    val_dir: Path | None = None
    annotations_dir: Path | None = None
    val_annotations_dir: Path | None = None
    skip_bad: bool = False
    resume: bool = False
    max_train_images: int | None = None
    seed: int = 0
    device: str = "cpu"
    workers: int = 0
    progress: bool = True


class DetectionDataset(Dataset):
    """LabelImg samples as (image tensor in [0, 1], torchvision target dict); optional augmentation."""

    def __init__(self, samples: list[Sample], classes: list[str], augment: bool = False, seed: int = 0) -> None:
        self.samples = samples
        self.class_index = {name: i + 1 for i, name in enumerate(classes)}  # 0 is the background
        self.augment = augment
        self.rng = random.Random(seed)

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, index: int) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        sample = self.samples[index]
        image = torch.from_numpy(read_rgb(sample.image_path)).permute(2, 0, 1).float().div_(255.0)
        objects = sample.annotation.objects
        boxes = torch.tensor([b.xyxy for b in objects], dtype=torch.float32).reshape(-1, 4)
        labels = torch.tensor([self.class_index[b.name] for b in objects], dtype=torch.int64)
        if self.augment:
            image, boxes = self._augment(image, boxes)
        return image, {"boxes": boxes, "labels": labels}

    def _augment(self, image: torch.Tensor, boxes: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        brightness, contrast = self.rng.uniform(0.75, 1.25), self.rng.uniform(0.8, 1.2)
        mean = image.mean()
        image = ((image - mean) * contrast + mean) * brightness
        image = image * torch.tensor([self.rng.uniform(0.9, 1.1) for _ in range(3)]).view(3, 1, 1)
        if self.rng.random() < 0.5:
            width = image.shape[2]
            image = image.flip(2)
            boxes = torch.stack([width - boxes[:, 2], boxes[:, 1], width - boxes[:, 0], boxes[:, 3]], dim=1)
        return image.clamp_(0.0, 1.0), boxes


def collate(batch: list) -> tuple[list, list]:
    return [item[0] for item in batch], [item[1] for item in batch]


def _seed_worker_augmentation(worker_id: int) -> None:
    """Give each loader worker's copy of the dataset its own augmentation stream: the copies would
    otherwise all repeat the main process's, every epoch. DataLoader seeds torch per worker and epoch."""
    info = torch.utils.data.get_worker_info()
    info.dataset.rng.seed(torch.initial_seed())


def _as_random_state(saved: Any) -> tuple:
    """``random.Random.getstate()`` back from ``torch.load``, which may return its tuples as lists."""
    version, internal, gauss = saved
    return int(version), tuple(int(v) for v in internal), gauss


#: What ``last.pth`` holds (``config``, ``weights``, ``settings`` and ``random`` only since later versions).
CHECKPOINT_KEYS = frozenset({"model", "optimiser", "schedule", "epoch", "best_map"})
#: The settings a resumed run keeps unless given others, with a new run's defaults where no preset is named.
RUN_SETTING_DEFAULTS = {"epochs": 10, "batch_size": 2}


def _run_setting(name: str, given: Any, own: Any, default: Any) -> Any:
    """A run's ``name``: ``given``, else the resumed run's ``own``, else ``default``; printed when ``given``
    changes ``own``."""
    if given is None:
        return default if own is None else own
    if own is not None and given != own:
        print(f"{name} {own} -> {given}")
    return given


def train_detector(settings: DetectorTrainSettings) -> dict[str, Any]:
    """Train; returns the summary also written to ``RUN/train_summary.json``."""
    out = Path(settings.out_dir)
    last = out / "last.pth"
    if settings.resume and not last.is_file():
        raise FileNotFoundError(f"nothing to resume: {last} does not exist")
    if not settings.resume and (out / "model.pth").exists():
        raise FileExistsError(f"{out} already holds a detector; pass --resume or choose another --out")
    torch.manual_seed(settings.seed)
    # On the CPU: the random generators' states must be CPU tensors; the weights move with load_state_dict.
    state = load_torch_file(last, "a detector training checkpoint") if settings.resume else None
    if state is not None and not (isinstance(state, dict) and CHECKPOINT_KEYS <= state.keys()):
        raise ValueError(f"{last} is not a detector training checkpoint (it lacks "
                         f"{sorted(CHECKPOINT_KEYS - set(state) if isinstance(state, dict) else CHECKPOINT_KEYS)}); "
                         f"resume a run that `kukapick detector train` wrote, or choose another --out")
    saved_config = state.get("config") if state is not None else None  # None in a last.pth of before
    saved_settings = state.get("settings", {}) if state is not None else {}  # {} in a last.pth of before
    if settings.preset is not None and settings.preset not in PRESETS:
        raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {settings.preset!r}")
    defaults = {name: PRESETS[settings.preset][name] if settings.preset else default
                for name, default in RUN_SETTING_DEFAULTS.items()}
    settings = replace(settings, **{name: _run_setting(name, getattr(settings, name), saved_settings.get(name), default)
                                    for name, default in defaults.items()})

    # 1. Data: the train and val folders, validated (a bad file stops the run unless --skip-bad). The
    # classes come first (given, the resumed run's, or the training data's), so that a validation
    # object of another class names its file before training starts.
    data = Path(settings.data_dir)
    train_dir = data / "train" if (data / "train").is_dir() else data
    val_dir = Path(settings.val_dir) if settings.val_dir else data / "val"
    known = settings.classes or (saved_config["classes"] if saved_config else None)
    train_samples, skipped = load_samples(train_dir, known, settings.annotations_dir, settings.skip_bad)
    if settings.max_train_images:
        train_samples = train_samples[: settings.max_train_images]
    if not train_samples:
        raise ValueError(f"need training images: found none usable in {train_dir}")
    classes = known or collect_classes(train_samples)
    if not classes:
        raise ValueError(f"no objects in the {len(train_samples)} training image(s) of {train_dir}: nothing to learn")
    if not known:
        print(f"classes (from the training data; --classes sets them): {classes}")
        for group in names_differing_in_case(classes):
            print(f"WARNING: classes {', '.join(map(repr, group))} differ only in case: a typo in an XML?")
    val_samples, val_skipped = load_samples(val_dir, classes, settings.val_annotations_dir, settings.skip_bad)
    for problem in skipped + val_skipped:
        print(f"skipped: {problem}")
    if not val_samples:
        raise ValueError(f"need validation images: found none usable in {val_dir}")
    # Without a scored object mAP is -1 every epoch and no epoch would ever count as the best.
    if not any(not box.difficult for s in val_samples for box in s.annotation.objects):
        raise ValueError(f"no validation objects to score in {val_dir} (its {len(val_samples)} image(s) hold no "
                         f"object, or only difficult ones); annotate some or pass another --val")
    train_set = DetectionDataset(train_samples, classes, augment=True, seed=settings.seed)
    loader = DataLoader(train_set, batch_size=settings.batch_size, shuffle=True, collate_fn=collate,
                        num_workers=settings.workers, generator=torch.Generator().manual_seed(settings.seed),
                        worker_init_fn=_seed_worker_augmentation)

    # 2. Model and optimiser: fresh from --weights, or rebuilt from the config last.pth was saved with
    # (a pretrained start freezes its norm layers and early stages, which the options alone do not say).
    # The settings that define the model must match on --resume; epochs, learning rate and the like may change.
    wanted = {"classes": classes, "backbone": settings.backbone, "min_size": settings.min_size,
              "max_size": settings.max_size, "weights": str(settings.weights)}
    if saved_config:
        saved = {**{key: saved_config.get(key) for key in wanted}, "weights": state["weights"]}
        if changes := settings_changes(saved, wanted):
            flags = " ".join(f"--{key.replace('_', '-')} {' '.join(map(str, saved[key])) if key == 'classes' else saved[key]}"
                             for key in wanted if saved[key] != wanted[key])
            raise ValueError(f"{last} was trained with other model settings ({'; '.join(changes)}); resume with "
                             f"the run's own ({flags}, or the --preset it was trained with) or choose another --out")
        config = DetectorConfig(**saved_config)
        model = build_model(config).to(settings.device)
    else:  # a fresh run, or a last.pth from before the config was saved: the options describe the model
        config = DetectorConfig(classes=classes, backbone=settings.backbone, min_size=settings.min_size,
                                max_size=settings.max_size)
        model = initial_model(config, "none" if settings.resume else settings.weights).to(settings.device)
    parameters = [p for p in model.parameters() if p.requires_grad]
    learning_rate = 0.01 if settings.learning_rate is None else settings.learning_rate  # a resume loads its own
    optimiser = torch.optim.SGD(parameters, lr=learning_rate, momentum=0.9, weight_decay=1e-4)
    total_iterations = settings.epochs * len(loader)
    warmup = min(200, max(total_iterations // 10, 1))

    def lr_factor(iteration: int) -> float:
        return min(1.0, (iteration + 1) / warmup) * 0.5 * (
            1 + math.cos(math.pi * min(iteration, total_iterations) / max(total_iterations, 1)))

    schedule = torch.optim.lr_scheduler.LambdaLR(optimiser, lr_factor)
    start_epoch, best_map, history = 0, -1.0, []
    if state is not None:
        try:
            model.load_state_dict(state["model"])
            optimiser.load_state_dict(state["optimiser"])
        except (RuntimeError, ValueError) as error:
            raise ValueError(f"{last} does not fit the model these options build ({str(error).splitlines()[0]}); "
                             f"resume with the run's own options or choose another --out") from error
        schedule.load_state_dict(state["schedule"])  # it holds the rate the run started with
        start_epoch, best_map = int(state["epoch"]) + 1, float(state["best_map"])
        history = list(state.get("history", []))
        if settings.learning_rate is not None and settings.learning_rate != schedule.base_lrs[0]:
            print(f"learning rate {schedule.base_lrs[0]:g} -> {settings.learning_rate:g} from epoch {start_epoch + 1}")
            for group in optimiser.param_groups:
                group["initial_lr"] = settings.learning_rate
                group["lr"] = settings.learning_rate * lr_factor(schedule.last_epoch)
            schedule.base_lrs = [settings.learning_rate] * len(optimiser.param_groups)
        if "random" in state:  # absent in a last.pth of before: the generators then start afresh
            loader.generator.set_state(state["random"]["order"])
            train_set.rng.setstate(_as_random_state(state["random"]["augmentation"]))
            # The RPN's and box head's sampling of boxes, on the CPU (a GPU's own generator is not saved).
            torch.set_rng_state(state["random"]["torch"])
    # The run's record of how its model was made: the config after initial_model set its norm.
    run_config = asdict(config)
    run_weights = str(state.get("weights", "none")) if state is not None else str(settings.weights)
    out.mkdir(parents=True, exist_ok=True)  # before the first save, whichever file that is

    checkpointed = start_epoch - 1  # the epoch (0-based) last.pth holds the run after

    def save_checkpoint(epoch: int) -> None:
        """``last.pth`` after ``epoch`` (0-based; -1: before the first), from which a resume goes on."""
        nonlocal checkpointed
        checkpoint = {"model": model.state_dict(), "optimiser": optimiser.state_dict(),
                      "schedule": schedule.state_dict(), "epoch": epoch, "best_map": best_map, "history": history,
                      "config": run_config, "weights": run_weights,
                      "settings": {name: getattr(settings, name) for name in RUN_SETTING_DEFAULTS},
                      "random": {"order": loader.generator.get_state(), "augmentation": train_set.rng.getstate(),
                                 "torch": torch.get_rng_state()}}
        save_atomic(lambda temporary: torch.save(checkpoint, temporary), last)
        checkpointed = epoch

    # 3. Epochs: train with a progress bar, validate in eval mode, keep the best and the last. A checkpoint
    # comes first: a run stopped in epoch 1, even after its model.pth, then resumes rather than stalls.
    if state is None:
        save_checkpoint(-1)
    validator = Detector(model, config, settings.device)
    try:
        for epoch in range(start_epoch, settings.epochs):
            model.train()
            bar = tqdm(loader, desc=f"epoch {epoch + 1}/{settings.epochs}", disable=not settings.progress)
            losses = []
            for images, targets in bar:
                images = [image.to(settings.device) for image in images]
                targets = [{k: v.to(settings.device) for k, v in t.items()} for t in targets]
                loss_parts = model(images, targets)
                loss = sum(loss_parts.values())
                optimiser.zero_grad()
                loss.backward()
                optimiser.step()
                schedule.step()
                losses.append(loss.item())
                bar.set_postfix(loss=f"{np.mean(losses[-20:]):.3f}",
                                cls=f"{loss_parts['loss_classifier'].item():.3f}",
                                box=f"{loss_parts['loss_box_reg'].item():.3f}")
            metrics = compute_map(validator, val_samples, classes)
            history.append({"epoch": epoch + 1, "train_loss": float(np.mean(losses)), "val_map": metrics["map"],
                            "val_ap_80": metrics["ap"]["0.8"]})
            print(f"epoch {epoch + 1}: loss {np.mean(losses):.3f}, val mAP {metrics['map']:.3f}, "
                  f"AP@0.8 {metrics['ap']['0.8']:.3f}")
            # A run always leaves a model.pth, even if no epoch beats the -1 that stands for "no score".
            if metrics["map"] > best_map or not (out / "model.pth").is_file():
                best_map = max(best_map, metrics["map"])
                save_model(model, config, out / "model.pth")
            save_checkpoint(epoch)
    except KeyboardInterrupt:  # the CLI exits 130; say what a --resume starts from
        done = checkpointed + 1
        print(f"interrupted in epoch {epoch + 1}: {last} holds the run "
              + (f"after epoch {done}" if done else "before its first epoch") + f"; --resume goes on from epoch {done + 1}")
        raise
    summary = {"settings": {k: str(v) if isinstance(v, Path) else v for k, v in asdict(settings).items()},
               "classes": classes, "train_images": len(train_samples), "val_images": len(val_samples),
               "learning_rate": schedule.base_lrs[0], "best_val_map": best_map, "history": history}
    write_json_atomic(out / "train_summary.json", summary)
    return summary

