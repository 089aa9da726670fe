"""``kukapick detector predict``: boxes, labels and scores drawn on images with OpenCV."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from kukapick.detection.dataset import read_rgb
from kukapick.detection.model import Detections, Detector
from kukapick.io import write_bytes_atomic

COLOURS_BGR = ((0, 200, 255), (255, 80, 40), (60, 220, 60), (200, 60, 200))
#: Formats a drawn image keeps; any other input is drawn as PNG.
DRAWN_SUFFIXES = (".jpg", ".jpeg", ".png")


def draw(rgb: np.ndarray, detections: Detections, classes: list[str]) -> np.ndarray:
    """A BGR copy of ``rgb`` with each box, its label and score."""
    image = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    for box, label, score in zip(detections.boxes_xyxy, detections.labels, detections.scores):
        colour = COLOURS_BGR[classes.index(label) % len(COLOURS_BGR)]
        x0, y0, x1, y1 = (int(round(v)) for v in box)
        cv2.rectangle(image, (x0, y0), (x1, y1), colour, 2)
        cv2.putText(image, f"{label} {score:.2f}", (x0, max(y0 - 4, 10)), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1,
                    cv2.LINE_AA)
    return image


def output_paths(images: list[Path], out_dir: Path) -> list[Path]:
    """Where each drawn image goes (``out_dir/<name>``, ``.png`` for other formats), checked up front.

    Refuses an image that is not there, a target that is one of the inputs (``--out`` being the image folder, say), two inputs with
    the same name, and a target that already exists: nothing is ever overwritten.
    """
    for path in images:  # named here, before OpenCV's own warning and the model's load
        if not Path(path).is_file():
            raise FileNotFoundError(f"image {path} not found")
    inputs = {Path(path).resolve() for path in images}
    targets: dict[Path, Path] = {}
    for path in images:
        path = Path(path)
        name = path.name if path.suffix.lower() in DRAWN_SUFFIXES else f"{path.stem}.png"
        target = Path(out_dir) / name
        if target.resolve() in inputs:
            raise FileExistsError(f"drawing {path} would overwrite the input image {target}; choose another --out")
        if target in targets:
            raise ValueError(f"{targets[target]} and {path} would both be drawn to {target}; predict them in "
                             f"separate runs with different --out folders")
        if target.exists():
            raise FileExistsError(f"{target} already exists (drawing {path}); choose another --out or remove it")
        targets[target] = path
    return list(targets)


def predict_files(model: Path, images: list[Path], out_dir: Path, score_threshold: float = 0.5,
                  classes: list[str] | None = None, device: str = "cpu") -> Iterator[tuple[Path, Detections]]:
    """Detect in each image, write ``out_dir/<name>`` with the boxes drawn, yield the detections."""
    targets = output_paths(images, out_dir)  # before the model loads: a clash costs nothing
    detector = Detector.load(model, classes=classes, device=device)
    for path, target in zip(images, targets):
        rgb = read_rgb(path)
        detections = detector.predict(rgb, score_threshold)
        ok, encoded = cv2.imencode(target.suffix, draw(rgb, detections, detector.config.classes))
        if not ok:
            raise ValueError(f"could not encode the drawn image for {path}")
        if target.exists():  # appeared while we worked: still never overwrite
            raise FileExistsError(f"{target} already exists (drawing {path}); choose another --out or remove it")
        write_bytes_atomic(target, encoded.tobytes())
        yield path, detections
