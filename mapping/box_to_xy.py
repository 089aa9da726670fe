"""Box-to-table mapping: detected pixel boxes -> the object's table (x, y) in metres.

``kukapick mapping dataset`` records, for objects placed at random in the tray, the box the trained
detector finds on the detector camera's image (not the ground-truth box) beside the object's true
(x, y). ``kukapick mapping train`` fits the original design's MLP, 4 -> 6 -> 10 -> 2 with ReLU and an
MSE loss, on inputs and outputs standardised with statistics stored in the checkpoint, split
0.4 / 0.4 / 0.2 (train / test / validation, as the original work) with early stopping on the
validation loss. The report sets it beside a geometric baseline with no learning: the ray through the
box centre, cut with the horizontal plane at the class's nominal centre height above the tray floor.
"""

from __future__ import annotations

import io
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from kukapick.io import save_figure_atomic, write_bytes_atomic

#: Height (m) of each class's centre above the tray floor at scale 1, for the geometric baseline.
NOMINAL_CENTRE_HEIGHT_M = {"duck": 0.045, "ball": 0.03}
SPLIT = (0.4, 0.4, 0.2)  # train, test, validation


# --- data ---------------------------------------------------------------------------------------
def record_dataset(detector_path: Path, samples: int, out_file: Path, seed: int = 0,
                   score_threshold: float = 0.5, progress: bool = True) -> dict[str, Any]:
    """Detect objects placed at random; write ``boxes_xyxy``, ``xy_m``, ``classes``, ``scales`` (.npz)."""
    import gymnasium as gym
    from tqdm import tqdm

    from kukapick.detection.model import Detector
    from kukapick.envs import DETECTOR_CAMERA

    out_file = Path(out_file)
    if out_file.exists():
        raise FileExistsError(f"{out_file} exists; choose another --out (datasets are never overwritten)")
    if samples <= 0:
        raise ValueError(f"samples must be positive, got {samples}")
    detector = Detector.load(Path(detector_path))
    env = gym.make("KukaPick-v0")
    base = env.unwrapped
    rng = np.random.default_rng(seed)
    rows: list[tuple] = []
    missed = {name: 0 for name in base.task.body_ids}
    bar = tqdm(total=samples, desc="mapping samples", disable=not progress)
    while len(rows) < samples:
        base.reset(seed=int(rng.integers(1 << 31)))
        detections = detector.predict(base.render_camera_frame(DETECTOR_CAMERA).rgb, score_threshold)
        for name, body_id in base.task.body_ids.items():
            box = detections.best(name)
            if box is None:
                missed[name] += 1
                continue
            rows.append((box, base.sim.body_pose(body_id)[0][:2], name, base.task.scales[name]))
            bar.update(1)
    bar.close()
    env.close()
    rows = rows[:samples]
    buffer = io.BytesIO()
    np.savez_compressed(buffer, boxes_xyxy=np.array([r[0] for r in rows], dtype=np.float32),
                        xy_m=np.array([r[1] for r in rows], dtype=np.float32), classes=np.array([r[2] for r in rows]),
                        scales=np.array([r[3] for r in rows], dtype=np.float32), detector=str(detector_path))
    write_bytes_atomic(out_file, buffer.getvalue())
    return {"samples": len(rows), "missed_detections": missed, "out": str(out_file)}


def load_dataset(path: Path) -> dict[str, np.ndarray]:
    """A mapping dataset; a clear error when the file is not one."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"mapping dataset not found: {path}")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError) as error:
        raise ValueError(f"{path} is not a mapping dataset (.npz): {error}") from error
    missing = {"boxes_xyxy", "xy_m", "classes"} - set(arrays)
    if missing:
        raise ValueError(f"{path} lacks the field(s) {sorted(missing)}")
    if arrays["boxes_xyxy"].ndim != 2 or arrays["boxes_xyxy"].shape[1] != 4 or len(arrays["xy_m"]) != len(arrays["boxes_xyxy"]):
        raise ValueError(f"{path}: boxes_xyxy must be (N, 4) and xy_m (N, 2)")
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
        temporary = Path(path).with_name(f".{Path(path).name}.tmp")
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        torch.save({"hidden": torch.tensor(self.hidden), "state": self.state_dict()}, temporary)
        os.replace(temporary, path)

    @classmethod
    def load(cls, path: Path) -> BoxToXY:
        path = Path(path)
        if path.is_dir():
            path = path / "mapping.pth"
        if not path.is_file():
            raise FileNotFoundError(f"mapping model not found: {path}")
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
        model = cls(tuple(int(h) for h in checkpoint["hidden"]))
        model.load_state_dict(checkpoint["state"])
        return model.eval()


@dataclass
class MappingTrainSettings:
    data_file: Path
    out_dir: Path
    hidden: tuple[int, ...] = (6, 10)
    max_epochs: int = 3000
    patience: int = 100
    learning_rate: float = 0.01
    batch_size: int = 256
    seed: int = 0


def train_mapping(settings: MappingTrainSettings) -> dict[str, Any]:
    """Fit the MLP; write ``mapping.pth``, ``report.json`` and ``error_histogram.png`` to the run."""
    from kukapick.envs import DETECTOR_CAMERA
    from kukapick.envs.sim import SceneLayout
    from kukapick.io import write_json_atomic

    out = Path(settings.out_dir)
    if (out / "mapping.pth").exists():
        raise FileExistsError(f"{out} already holds a mapping model; choose another --out")
    data = load_dataset(settings.data_file)
    boxes, xy, classes = data["boxes_xyxy"].astype(np.float32), data["xy_m"].astype(np.float32), data["classes"]
    parts = split_indices(len(boxes), settings.seed)
    torch.manual_seed(settings.seed)
    model = BoxToXY(settings.hidden)
    model.fit_normalisation(boxes[parts["train"]], xy[parts["train"]])
    optimiser = torch.optim.Adam(model.parameters(), lr=settings.learning_rate)
    tensors = {k: (torch.as_tensor(boxes[i]), torch.as_tensor(xy[i])) for k, i in parts.items()}
    target_of = lambda name: (tensors[name][1] - model.output_mean) / model.output_std  # noqa: E731
    best, best_state, stale, history = float("inf"), None, 0, []
    generator = torch.Generator().manual_seed(settings.seed)
    for epoch in range(settings.max_epochs):
        model.train()
        order = torch.randperm(len(parts["train"]), generator=generator)
        for start in range(0, len(order), settings.batch_size):
            batch = order[start:start + settings.batch_size]
            loss = nn.functional.mse_loss(model.forward_normalised(tensors["train"][0][batch]), target_of("train")[batch])
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
        with torch.no_grad():
            val_loss = float(nn.functional.mse_loss(model.forward_normalised(tensors["val"][0]), target_of("val")))
        history.append(val_loss)
        if val_loss < best - 1e-7:
            best, best_state, stale = val_loss, {k: v.clone() for k, v in model.state_dict().items()}, 0
        else:
            stale += 1
            if stale >= settings.patience:
                break
    model.load_state_dict(best_state)
    model.eval()
    test = parts["test"]
    with torch.no_grad():
        predicted = model(tensors["test"][0]).numpy()
    mlp_error = np.linalg.norm(predicted - xy[test], axis=1)
    floor = SceneLayout().tray_floor_z_m
    baseline = np.array([DETECTOR_CAMERA.back_project_to_plane(
        (b[0] + b[2]) / 2, (b[1] + b[3]) / 2, floor + NOMINAL_CENTRE_HEIGHT_M.get(str(c), 0.04))[:2]
        for b, c in zip(boxes[test], classes[test])])
    baseline_error = np.linalg.norm(baseline - xy[test], axis=1)
    report = {"samples": len(boxes), "split": {k: len(v) for k, v in parts.items()}, "epochs": len(history),
              "best_val_loss": best, "hidden": list(settings.hidden),
              "mlp": error_stats(mlp_error, classes[test]), "geometric_baseline": error_stats(baseline_error, classes[test])}
    out.mkdir(parents=True, exist_ok=True)
    model.save(out / "mapping.pth")
    write_json_atomic(out / "report.json", report)
    plot_errors(mlp_error, baseline_error, out / "error_histogram.png")
    return report


def error_stats(errors_m: np.ndarray, classes: np.ndarray) -> dict[str, Any]:
    def stats(values: np.ndarray) -> dict[str, float]:
        return {"median_m": float(np.median(values)), "p95_m": float(np.percentile(values, 95)),
                "max_m": float(values.max()), "n": int(len(values))}

    return {**stats(errors_m), "per_class": {str(c): stats(errors_m[classes == c]) for c in np.unique(classes)}}


def plot_errors(mlp_error: np.ndarray, baseline_error: np.ndarray, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(6, 3.6))
    bins = np.linspace(0, max(np.percentile(baseline_error, 99), np.percentile(mlp_error, 99)), 40)
    axis.hist(mlp_error * 1000, bins=bins * 1000, alpha=0.7, label="MLP 4-6-10-2")
    axis.hist(baseline_error * 1000, bins=bins * 1000, alpha=0.5, label="back-projection baseline")
    axis.set(xlabel="position error on the test split (mm)", ylabel="samples")
    axis.legend()
    axis.grid(alpha=0.3)
    figure.tight_layout()
    save_figure_atomic(figure, png)
