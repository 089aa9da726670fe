"""Box-to-table mapping: detected pixel boxes -> the object's table (x, y) in metres.

``kukapick mapping dataset`` records, for objects placed at random in the tray, the box the trained
detector finds on the detector camera's image (not the ground-truth box) beside the object's true
(x, y) and centre height z. ``kukapick mapping train`` fits the original design's MLP, 4 -> 6 -> 10 -> 2
with ReLU and an MSE loss, on inputs and outputs standardised with statistics stored in the
checkpoint, split 0.4 / 0.4 / 0.2 (train / test / validation, as the original work) with early
stopping on the validation loss. By default it fits one such MLP per class (the class is known from
the detection), keeps the best of ``restarts`` seeds on the validation split, and halves Adam's
learning rate when the validation loss stalls. The report sets it beside a geometric baseline with no
learning: the ray through the box centre, cut with the horizontal plane at the class's nominal centre
height above the tray floor.
"""

from __future__ import annotations

import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from kukapick.io import load_torch_file, save_atomic, save_figure_atomic

#: Height (m) of each class's centre above the tray floor at scale 1, for the geometric baseline.
NOMINAL_CENTRE_HEIGHT_M = {"duck": 0.045, "ball": 0.03}
SPLIT = (0.4, 0.4, 0.2)  # train, test, validation


# --- data ---------------------------------------------------------------------------------------
def _record_scenes(detector_path: str, scene_seeds: list[int], score_threshold: float,
                   progress: bool) -> tuple[list[tuple], dict[str, int]]:
    """Rows (box xyxy px, true xy m, class, scale, centre height above the tray floor m) of the
    scenes reset with ``scene_seeds``, in that order, and the detections missed per class."""
    import gymnasium as gym
    from tqdm import tqdm

    from kukapick.detection.model import Detector
    from kukapick.envs import DETECTOR_CAMERA
    from kukapick.envs.task import OBJECT_CLASSES

    detector = Detector.load(Path(detector_path))
    env = gym.make("KukaPick-v0")
    base = env.unwrapped
    rows: list[tuple] = []
    missed = {name: 0 for name in OBJECT_CLASSES}
    for scene_seed in tqdm(scene_seeds, desc="mapping scenes", disable=not progress):
        base.reset(seed=scene_seed)
        detections = detector.predict(base.render_camera_frame(DETECTOR_CAMERA).rgb, score_threshold)
        for name, body_id in base.task.body_ids.items():
            box = detections.best(name)
            if box is None:
                missed[name] += 1
                continue
            position = base.sim.body_pose(body_id)[0]
            rows.append((np.asarray(box, dtype=np.float32), position[:2], name, base.task.scales[name],
                         position[2] - base.sim.layout.tray_floor_z_m))
    env.close()
    return rows, missed


def record_dataset(detector_path: Path, samples: int, out_file: Path, seed: int = 0,
                   score_threshold: float = 0.5, progress: bool = True, workers: int = 1) -> dict[str, Any]:
    """Detect objects placed at random; write ``boxes_xyxy``, ``xy_m``, ``z_m`` (centre height above the
    tray floor), ``classes`` and ``scales`` (.npz).

    Scene seeds are drawn from ``seed`` in order and each scene gives one row per detected object;
    ``workers > 1`` splits the scenes over processes, and the rows equal the serial run's.
    """
    from concurrent.futures import ProcessPoolExecutor

    from kukapick.envs.task import OBJECT_CLASSES

    out_file = Path(out_file)
    if out_file.exists():
        raise FileExistsError(f"{out_file} exists; choose another --out (datasets are never overwritten)")
    if samples <= 0:
        raise ValueError(f"samples must be positive, got {samples}")
    if workers <= 0:
        raise ValueError(f"workers must be positive, got {workers}")
    if not Path(detector_path).exists():
        raise FileNotFoundError(f"detector run not found: {detector_path}")
    rng = np.random.default_rng(seed)
    rows: list[tuple] = []
    missed = {name: 0 for name in OBJECT_CLASSES}
    while len(rows) < samples:
        needed = -(-(samples - len(rows)) // len(OBJECT_CLASSES))  # scenes, if every object is found
        scene_seeds = [int(s) for s in rng.integers(1 << 31, size=needed)]
        if workers == 1 or needed < workers:
            parts = [_record_scenes(str(detector_path), scene_seeds, score_threshold, progress)]
        else:
            size = -(-needed // workers)
            chunks = [scene_seeds[i:i + size] for i in range(0, needed, size)]
            # One torch thread per worker: on a small machine, workers x torch's default threads
            # oversubscribe the cores and the detector runs several times slower than serially.
            with ProcessPoolExecutor(len(chunks), initializer=torch.set_num_threads, initargs=(1,)) as pool:
                parts = list(pool.map(_record_scenes, [str(detector_path)] * len(chunks), chunks,
                                      [score_threshold] * len(chunks), [progress] + [False] * (len(chunks) - 1)))
        for part_rows, part_missed in parts:
            rows += part_rows
            for name, count in part_missed.items():
                missed[name] = missed.get(name, 0) + count
        if not any(part_rows for part_rows, _ in parts):
            raise ValueError(f"the detector found no object in {needed} scenes; is {detector_path} trained?")
    rows = rows[:samples]
    arrays = {"boxes_xyxy": np.array([r[0] for r in rows], dtype=np.float32),
              "xy_m": np.array([r[1] for r in rows], dtype=np.float32), "classes": np.array([r[2] for r in rows]),
              "scales": np.array([r[3] for r in rows], dtype=np.float32),
              "z_m": np.array([r[4] for r in rows], dtype=np.float32), "detector": str(detector_path)}
    save_atomic(lambda temporary: np.savez_compressed(temporary, **arrays), out_file)
    return {"samples": len(rows), "missed_detections": missed, "out": str(out_file)}


def load_dataset(path: Path) -> dict[str, np.ndarray]:
    """A mapping dataset; a clear error when the file is not one."""
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"{path} is a folder, not a mapping dataset (.npz of `kukapick mapping dataset`)")
    if not path.is_file():
        raise FileNotFoundError(f"mapping dataset not found: {path}")
    if not zipfile.is_zipfile(path):  # np.load would read a .npy's one array, or any other file as a pickle
        raise ValueError(f"{path} is not a mapping dataset (.npz): not a zip archive of named arrays")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as error:
        reason = "it holds pickled objects, which kukapick never loads" if "allow_pickle" in str(error) else error
        raise ValueError(f"{path} is not a mapping dataset (.npz): {reason}") from error
    missing = {"boxes_xyxy", "xy_m", "classes"} - set(arrays)
    if missing:
        raise ValueError(f"{path} lacks the field(s) {sorted(missing)}")
    n = len(arrays["boxes_xyxy"])
    expected = {"boxes_xyxy": (n, 4), "xy_m": (n, 2), "classes": (n,), "scales": (n,), "z_m": (n,)}
    for name, shape in expected.items():
        if name in arrays and arrays[name].shape != shape:
            raise ValueError(f"{path}: {name} is {arrays[name].shape}, expected {shape} (N = {n} boxes)")
    for name in ("boxes_xyxy", "xy_m", "scales", "z_m"):  # a NaN would leave the fit no best epoch
        if name in arrays and not np.isfinite(arrays[name]).all():
            rows = np.flatnonzero(~np.isfinite(arrays[name].reshape(n, -1)).all(axis=1))
            raise ValueError(f"{path}: {name} is not finite in row {int(rows[0])} ({len(rows)} row(s) in all)")
    return arrays


def split_indices(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    order = np.random.default_rng(seed).permutation(n)
    n_train, n_test = int(SPLIT[0] * n), int(SPLIT[1] * n)
    return {"train": order[:n_train], "test": order[n_train:n_train + n_test], "val": order[n_train + n_test:]}


# --- model --------------------------------------------------------------------------------------
class BoxToXY(nn.Module):
    """MLP from a pixel box to table (x, y), with its standardisation statistics as buffers."""

    def __init__(self, hidden: tuple[int, ...] = (6, 10)) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        width = 4
        for size in hidden:
            layers += [nn.Linear(width, size), nn.ReLU()]
            width = size
        layers.append(nn.Linear(width, 2))
        self.net = nn.Sequential(*layers)
        self.hidden = tuple(hidden)
        for name, size in (("input_mean", 4), ("input_std", 4), ("output_mean", 2), ("output_std", 2)):
            self.register_buffer(name, torch.zeros(size) if "mean" in name else torch.ones(size))

    def fit_normalisation(self, boxes: np.ndarray, xy: np.ndarray) -> None:
        self.input_mean.copy_(torch.as_tensor(boxes.mean(0)))
        self.input_std.copy_(torch.as_tensor(boxes.std(0) + 1e-6))
        self.output_mean.copy_(torch.as_tensor(xy.mean(0)))
        self.output_std.copy_(torch.as_tensor(xy.std(0) + 1e-9))

    def forward_normalised(self, boxes: torch.Tensor) -> torch.Tensor:
        return self.net((boxes - self.input_mean) / self.input_std)

    def forward(self, boxes: torch.Tensor) -> torch.Tensor:
        """(N, 4) boxes xyxy in pixels -> (N, 2) table x, y in metres."""
        return self.forward_normalised(boxes) * self.output_std + self.output_mean

    def predict(self, box_xyxy: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return self(torch.as_tensor(np.asarray(box_xyxy, dtype=np.float32).reshape(-1, 4)))[0].numpy()

    def save(self, path: Path) -> None:
        payload = {"hidden": torch.tensor(self.hidden), "state": self.state_dict()}
        save_atomic(lambda temporary: torch.save(payload, temporary), path)

    @classmethod
    def load(cls, path: Path) -> BoxToXY:
        checkpoint = _read_checkpoint(path)
        if "hidden" not in checkpoint:
            raise ValueError(f"{path} holds one model per class: load it with MappingSet.load")
        model = cls(tuple(int(h) for h in checkpoint["hidden"]))
        model.load_state_dict(checkpoint["state"])
        return model.eval()


def height_features(boxes_xyxy: np.ndarray) -> np.ndarray:
    """(N, 4) boxes xyxy in pixels -> (N, 5) features [1, x1, y1, x2, y2] of the linear height model."""
    boxes = np.asarray(boxes_xyxy, dtype=np.float64).reshape(-1, 4)
    return np.hstack([np.ones((len(boxes), 1)), boxes])


def fit_height(boxes_xyxy: np.ndarray, z_m: np.ndarray) -> np.ndarray:
    """Least-squares coefficients (5,) of the centre height above the tray floor (m), linear in the box."""
    coefficients, *_ = np.linalg.lstsq(height_features(boxes_xyxy), np.asarray(z_m, dtype=np.float64), rcond=None)
    return coefficients


class MappingSet:
    """One :class:`BoxToXY` per class, or one shared by all (key ``"*"``), saved as ``mapping.pth``;
    optionally, per class, a linear model of the object's centre height above the tray floor (m)
    from its box (the height scales with the object's random size, which the box shows)."""

    SHARED = "*"

    def __init__(self, models: dict[str, BoxToXY], heights: dict[str, np.ndarray] | None = None) -> None:
        if not models:
            raise ValueError("a mapping needs at least one model")
        self.models = dict(models)
        self.heights = {name: np.asarray(c, dtype=np.float64) for name, c in (heights or {}).items()}

    def predict_height(self, box_xyxy: np.ndarray, class_name: str) -> float | None:
        """Centre height (m) above the tray floor of a ``class_name`` object, or None without a height model."""
        coefficients = self.heights.get(class_name, self.heights.get(self.SHARED))
        if coefficients is None:
            return None
        return float(height_features(box_xyxy)[0] @ coefficients)

    @property
    def per_class(self) -> bool:
        return self.SHARED not in self.models

    @property
    def classes(self) -> list[str]:
        """The classes it places: its per-class models', or all of ``OBJECT_CLASSES`` for a shared model."""
        from kukapick.envs.task import OBJECT_CLASSES

        return sorted(self.models) if self.per_class else list(OBJECT_CLASSES)

    def model_for(self, class_name: str) -> BoxToXY:
        model = self.models.get(class_name, self.models.get(self.SHARED))
        if model is None:
            raise KeyError(f"the mapping has no model for class {class_name!r} (it has {sorted(self.models)})")
        return model

    def predict(self, box_xyxy: np.ndarray, class_name: str) -> np.ndarray:
        """Box xyxy in pixels of a ``class_name`` object -> its table (x, y) in metres."""
        return self.model_for(class_name).predict(box_xyxy)

    def predict_many(self, boxes_xyxy: np.ndarray, classes: np.ndarray) -> np.ndarray:
        """(N, 4) boxes in pixels with their N class names -> (N, 2) table x, y in metres."""
        out = np.zeros((len(boxes_xyxy), 2), dtype=np.float32)
        tensor = torch.as_tensor(np.asarray(boxes_xyxy, dtype=np.float32))
        with torch.no_grad():
            for name in np.unique(classes):
                rows = np.flatnonzero(classes == name)
                out[rows] = self.model_for(str(name))(tensor[rows]).numpy()
        return out

    def save(self, path: Path) -> None:
        payload = {"format": 2, "models": {name: {"hidden": torch.tensor(m.hidden), "state": m.state_dict()}
                                           for name, m in self.models.items()},
                   "heights": {name: torch.as_tensor(c) for name, c in self.heights.items()}}
        save_atomic(lambda temporary: torch.save(payload, temporary), path)

    @classmethod
    def load(cls, path: Path) -> MappingSet:
        """A run folder or ``mapping.pth``; a single-model checkpoint (format 1) becomes a shared model."""
        checkpoint = _read_checkpoint(path)
        if "models" not in checkpoint:
            return cls({cls.SHARED: BoxToXY.load(path)})
        models = {}
        for name, entry in checkpoint["models"].items():
            model = BoxToXY(tuple(int(h) for h in entry["hidden"]))
            model.load_state_dict(entry["state"])
            models[name] = model.eval()
        return cls(models, {name: c.numpy() for name, c in checkpoint.get("heights", {}).items()})


@dataclass
class MappingTrainSettings:
    """How ``kukapick mapping train`` fits the mapping (epochs, learning rates, seeds)."""

    data_file: Path
    out_dir: Path
    hidden: tuple[int, ...] = (6, 10)
    max_epochs: int = 3000
    patience: int = 300
    learning_rate: float = 0.01
    #: The learning rate halves after this many epochs without a better validation loss (0: constant).
    lr_patience: int = 50
    min_learning_rate: float = 1e-4
    batch_size: int = 256
    seed: int = 0
    #: One MLP per class (the detection names the class) rather than one for all.
    per_class: bool = True
    #: Seeds ``seed .. seed + restarts - 1`` are fitted; the lowest validation loss is kept.
    restarts: int = 5


def fit_mlp(boxes: np.ndarray, xy: np.ndarray, train: np.ndarray, val: np.ndarray,
            settings: MappingTrainSettings, seed: int) -> tuple[BoxToXY, float, int]:
    """Fit one MLP on rows ``train`` with early stopping on rows ``val``.

    Returns (model at its best validation loss, that loss in standardised units, epochs run).
    """
    if len(train) == 0 or len(val) == 0:
        raise ValueError("cannot fit the mapping: the train or validation split is empty")
    torch.manual_seed(seed)
    model = BoxToXY(settings.hidden)
    model.fit_normalisation(boxes[train], xy[train])
    optimiser = torch.optim.Adam(model.parameters(), lr=settings.learning_rate)
    scheduler = (torch.optim.lr_scheduler.ReduceLROnPlateau(
        optimiser, factor=0.5, patience=settings.lr_patience, min_lr=settings.min_learning_rate)
        if settings.lr_patience > 0 else None)
    inputs = {name: torch.as_tensor(boxes[rows]) for name, rows in (("train", train), ("val", val))}
    targets = {name: (torch.as_tensor(xy[rows]) - model.output_mean) / model.output_std
               for name, rows in (("train", train), ("val", val))}
    best, best_state, stale, epochs = float("inf"), None, 0, 0
    generator = torch.Generator().manual_seed(seed)
    for epochs in range(1, settings.max_epochs + 1):
        model.train()
        order = torch.randperm(len(train), generator=generator)
        for start in range(0, len(order), settings.batch_size):
            batch = order[start:start + settings.batch_size]
            loss = nn.functional.mse_loss(model.forward_normalised(inputs["train"][batch]), targets["train"][batch])
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
        with torch.no_grad():
            val_loss = float(nn.functional.mse_loss(model.forward_normalised(inputs["val"]), targets["val"]))
        if scheduler is not None:
            scheduler.step(val_loss)
        if val_loss < best - 1e-7:
            best, best_state, stale = val_loss, {k: v.clone() for k, v in model.state_dict().items()}, 0
        else:
            stale += 1
            if stale >= settings.patience:
                break
    model.load_state_dict(best_state)
    return model.eval(), best, epochs


#: What :func:`train_mapping` writes into its run folder.
MAPPING_RUN_FILES = ("mapping.pth", "report.json", "error_histogram.png")


def train_mapping(settings: MappingTrainSettings) -> dict[str, Any]:
    """Fit the MLP(s); write ``mapping.pth``, ``report.json`` and ``error_histogram.png`` to the run."""
    from kukapick.envs import DETECTOR_CAMERA
    from kukapick.envs.sim import SceneLayout
    from kukapick.io import write_json_atomic

    out = Path(settings.out_dir)
    if (out / "mapping.pth").exists():
        raise FileExistsError(f"{out} already holds a mapping model; choose another --out")
    if taken := [name for name in MAPPING_RUN_FILES if (out / name).exists()]:  # another run's, or the user's own
        raise FileExistsError(f"{out} holds {', '.join(taken)}, which a mapping run would overwrite; choose another --out")
    if settings.restarts <= 0:
        raise ValueError(f"restarts must be positive, got {settings.restarts}")
    data = load_dataset(settings.data_file)
    boxes, xy, classes = data["boxes_xyxy"].astype(np.float32), data["xy_m"].astype(np.float32), data["classes"]
    classes = classes.astype(str)
    parts = split_indices(len(boxes), settings.seed)
    groups = ({str(c): classes == c for c in np.unique(classes)} if settings.per_class
              else {MappingSet.SHARED: np.ones(len(boxes), dtype=bool)})
    models: dict[str, BoxToXY] = {}
    fits: dict[str, Any] = {}
    for name, member in groups.items():
        train, val = parts["train"][member[parts["train"]]], parts["val"][member[parts["val"]]]
        if len(train) == 0 or len(val) == 0:
            group = "the dataset" if name == MappingSet.SHARED else f"class {name!r}"
            raise ValueError(f"{settings.data_file}: {group} has {int(member.sum())} row(s), {len(train)} of them "
                             f"for training and {len(val)} for validation; record more samples"
                             + (" or fit one MLP for all classes (--shared)" if settings.per_class else ""))
        tries = [fit_mlp(boxes, xy, train, val, settings, settings.seed + k) for k in range(settings.restarts)]
        best = min(range(len(tries)), key=lambda k: tries[k][1])
        models[name] = tries[best][0]
        fits[name] = {"train": len(train), "val": len(val), "best_seed": settings.seed + best,
                      "best_val_loss": tries[best][1], "epochs": tries[best][2],
                      "val_loss_per_seed": [t[1] for t in tries]}
    heights: dict[str, np.ndarray] = {}
    if "z_m" in data:
        z = data["z_m"].astype(np.float64)
        for name, member in groups.items():
            train = parts["train"][member[parts["train"]]]
            heights[name] = fit_height(boxes[train], z[train])
    mapping = MappingSet(models, heights)
    test = parts["test"]
    mlp_error = np.linalg.norm(mapping.predict_many(boxes[test], classes[test]) - xy[test], axis=1)
    floor = SceneLayout().tray_floor_z_m
    baseline = np.array([DETECTOR_CAMERA.back_project_to_plane(
        (b[0] + b[2]) / 2, (b[1] + b[3]) / 2, floor + NOMINAL_CENTRE_HEIGHT_M.get(str(c), 0.04))[:2]
        for b, c in zip(boxes[test], classes[test])])
    baseline_error = np.linalg.norm(baseline - xy[test], axis=1)
    height = {}
    if heights:
        predicted_z = np.array([mapping.predict_height(b, str(c)) for b, c in zip(boxes[test], classes[test])])
        nominal_z = np.array([NOMINAL_CENTRE_HEIGHT_M.get(str(c), 0.04) for c in classes[test]])
        height = {"height_model": error_stats(np.abs(predicted_z - data["z_m"][test]), classes[test]),
                  "height_nominal": error_stats(np.abs(nominal_z - data["z_m"][test]), classes[test])}
    report = {"samples": len(boxes), "split": {k: len(v) for k, v in parts.items()},
              "hidden": list(settings.hidden), "per_class_models": settings.per_class,
              "restarts": settings.restarts, "learning_rate": settings.learning_rate,
              "lr_patience": settings.lr_patience, "fits": fits,
              "epochs": max(f["epochs"] for f in fits.values()),
              "mlp": error_stats(mlp_error, classes[test]), "geometric_baseline": error_stats(baseline_error, classes[test]),
              **height}
    out.mkdir(parents=True, exist_ok=True)
    mapping.save(out / "mapping.pth")
    write_json_atomic(out / "report.json", report)
    label = "MLP " + "-".join(str(n) for n in (4, *settings.hidden, 2)) + (" per class" if settings.per_class else "")
    plot_errors(mlp_error, baseline_error, out / "error_histogram.png", label)
    return report


def error_stats(errors_m: np.ndarray, classes: np.ndarray) -> dict[str, Any]:
    def stats(values: np.ndarray) -> dict[str, float]:
        return {"median_m": float(np.median(values)), "p95_m": float(np.percentile(values, 95)),
                "max_m": float(values.max()), "n": int(len(values))}

    return {**stats(errors_m), "per_class": {str(c): stats(errors_m[classes == c]) for c in np.unique(classes)}}


def plot_errors(mlp_error: np.ndarray, baseline_error: np.ndarray, png: Path, label: str = "MLP 4-6-10-2") -> None:
    """Histogram (mm) of the MLP's and the baseline's test errors, written atomically to ``png``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(6, 3.6))
    bins = np.linspace(0, max(np.percentile(baseline_error, 99), np.percentile(mlp_error, 99)), 40)
    axis.hist(mlp_error * 1000, bins=bins * 1000, alpha=0.7, label=label)
    axis.hist(baseline_error * 1000, bins=bins * 1000, alpha=0.5, label="back-projection baseline")
    axis.set(xlabel="position error on the test split (mm)", ylabel="samples")
    axis.legend()
    axis.grid(alpha=0.3)
    figure.tight_layout()
    save_figure_atomic(figure, png)


def _read_checkpoint(path: Path) -> dict:
    """A mapping checkpoint (one model's ``hidden`` and ``state``, or per-class ``models``); ValueError
    naming the file when it is none (a detector's ``model.pth``, say)."""
    path = _checkpoint_path(path)
    checkpoint = load_torch_file(path, "a mapping model")
    if not isinstance(checkpoint, dict) or not ("models" in checkpoint or {"hidden", "state"} <= checkpoint.keys()):
        raise ValueError(f"{path} is not a mapping model: it holds neither 'models' nor 'hidden' and 'state'")
    return checkpoint


def _checkpoint_path(path: Path) -> Path:
    """``mapping.pth`` of a run folder, or the file itself; FileNotFoundError if it is not there."""
    path = Path(path)
    if path.is_dir():
        path = path / "mapping.pth"
    if not path.is_file():
        raise FileNotFoundError(f"mapping model not found: {path}")
    return path
