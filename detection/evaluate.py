"""Detector evaluation: mAP and AP at chosen IoUs by torchmetrics, PR curves, TP/FN/FP, speed.

AP figures come from torchmetrics' ``MeanAveragePrecision`` (COCO protocol, 101-point interpolation,
``faster_coco_eval`` backend): mAP@[.5:.95] and AP50 from its summary; AP at 0.8/0.85/0.9, per class,
as the mean over recall of its precision array (``extended_summary=True``), which is how COCO turns
that array into AP. ``difficult`` objects are passed as COCO's ``iscrowd``: such an object is never a
miss, and a detection is ignored (neither hit nor false positive) when it hits no other object and at
least the IoU threshold of *its own* area lies inside the difficult box. An undefined figure (the AP
of a class with no scored object in the data, torchmetrics' -1) is None: ``null`` in the JSON report,
"n/a" when printed.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torchmetrics.detection import MeanAveragePrecision
from torchvision.ops import box_iou

from kukapick.detection.dataset import Sample, read_rgb
from kukapick.detection.labelimg import AnnotationError
from kukapick.detection.model import Detector
from kukapick.io import save_figure_atomic

REPORT_IOUS = (0.5, 0.8, 0.85, 0.9)


def targets_of(sample: Sample, classes: list[str]) -> dict[str, torch.Tensor]:
    """torchmetrics' target dict of one sample; an object of a class outside ``classes`` names its file."""
    objects = sample.annotation.objects
    for index, box in enumerate(objects):
        if box.name not in classes:
            raise AnnotationError(f"{sample.xml_path}: object {index + 1} ({box.name}): unknown class, expected "
                                  f"one of {classes}")
    return {"boxes": torch.tensor([b.xyxy for b in objects], dtype=torch.float32).reshape(-1, 4),
            "labels": torch.tensor([classes.index(b.name) + 1 for b in objects], dtype=torch.int64),
            "iscrowd": torch.tensor([int(b.difficult) for b in objects], dtype=torch.int64)}


def predictions_of(detector: Detector, image: np.ndarray) -> dict[str, torch.Tensor]:
    detections = detector.predict(image, score_threshold=0.0)
    classes = detector.config.classes
    return {"boxes": torch.as_tensor(detections.boxes_xyxy, dtype=torch.float32).reshape(-1, 4),
            "scores": torch.as_tensor(detections.scores, dtype=torch.float32),
            "labels": torch.tensor([classes.index(n) + 1 for n in detections.labels], dtype=torch.int64)}


def average_precision(predictions: list[dict], targets: list[dict], classes: list[str]) -> dict[str, Any]:
    """mAP@[.5:.95], AP at :data:`REPORT_IOUS` overall and per class, and the PR curves behind them."""
    summary = MeanAveragePrecision(box_format="xyxy", iou_type="bbox", class_metrics=True,
                                   backend="faster_coco_eval")
    summary.update(predictions, targets)
    overall = summary.compute()
    at_ious = MeanAveragePrecision(box_format="xyxy", iou_type="bbox", iou_thresholds=list(REPORT_IOUS),
                                   class_metrics=True, extended_summary=True, backend="faster_coco_eval")
    at_ious.update(predictions, targets)
    extended = at_ious.compute()
    precision = extended["precision"].numpy()  # (IoU, recall 101, class, area, max detections)
    label_ids = [int(i) for i in extended["classes"]] if extended["classes"].ndim else [int(extended["classes"])]

    def ap(curve: np.ndarray) -> float | None:
        valid = curve[curve > -1]  # all -1 for a class with no scored object
        return float(valid.mean()) if valid.size else None

    ap_at = {f"{iou:g}": ap(precision[t, :, :, 0, -1]) for t, iou in enumerate(REPORT_IOUS)}
    per_class = {}
    for k, label_id in enumerate(label_ids):
        name = classes[label_id - 1]
        per_class[name] = {f"ap_{iou:g}": ap(precision[t, :, k, 0, -1]) for t, iou in enumerate(REPORT_IOUS)}
        per_class[name]["map"] = _defined(overall["map_per_class"].reshape(-1)[k])
    curves = {f"{iou:g}": {classes[label_id - 1]: precision[t, :, k, 0, -1].tolist()
                           for k, label_id in enumerate(label_ids)} for t, iou in enumerate(REPORT_IOUS)}
    return {"map": _defined(overall["map"]), "map_50": _defined(overall["map_50"]), "ap": ap_at,
            "per_class": per_class, "pr_curves": curves}


def _defined(value: torch.Tensor) -> float | None:
    """A torchmetrics summary figure, None for its -1 ("nothing to score")."""
    return None if float(value) == -1 else float(value)


def format_ap(value: float | None) -> str:
    """An AP figure for printing: three decimals, or "n/a" when undefined (see the module docstring)."""
    return "n/a" if value is None else f"{value:.3f}"


def compute_map(detector: Detector, samples: list[Sample], classes: list[str]) -> dict[str, Any]:
    """AP figures of ``detector`` on ``samples`` (used for validation during training)."""
    predictions = [predictions_of(detector, read_rgb(s.image_path)) for s in samples]
    return average_precision(predictions, [targets_of(s, classes) for s in samples], classes)


def count_matches(predictions: list[dict], targets: list[dict], classes: list[str],
                  score_threshold: float = 0.95, iou_threshold: float = 0.8) -> dict[str, dict[str, int]]:
    """TP / FN / FP per class: greedy one-to-one matching, best score first, as the seed's table.

    Detections scoring above ``score_threshold`` count; a hit has IoU above ``iou_threshold`` with a
    not yet matched, not difficult object of its class. A difficult object (``iscrowd``) is never a
    miss, and a detection that hits no other object is not a false positive when its *IoU* with a
    difficult object exceeds ``iou_threshold``. The AP's rule differs: COCO ignores such a detection
    when the share of the *detection's own area* inside the difficult box reaches the threshold, so a
    small detection within a large difficult box is ignored by the AP but a false positive here."""
    counts = {name: {"tp": 0, "fn": 0, "fp": 0} for name in classes}
    for prediction, target in zip(predictions, targets):
        difficult = target["iscrowd"].bool()
        for class_id, name in enumerate(classes, start=1):
            keep = (prediction["labels"] == class_id) & (prediction["scores"] > score_threshold)
            boxes = prediction["boxes"][keep][prediction["scores"][keep].argsort(descending=True)]
            of_class = target["labels"] == class_id
            truth, ignored = target["boxes"][of_class & ~difficult], target["boxes"][of_class & difficult]
            matched = torch.zeros(len(truth), dtype=torch.bool)
            for box in boxes:
                ious = box_iou(box[None], truth)[0].masked_fill(matched, -1.0)
                if ious.numel() and ious.max() > iou_threshold:
                    matched[ious.argmax()] = True
                    counts[name]["tp"] += 1
                elif not (len(ignored) and box_iou(box[None], ignored).max() > iou_threshold):
                    counts[name]["fp"] += 1
            counts[name]["fn"] += int((~matched).sum())
    return counts


def evaluate_detector(detector: Detector, samples: list[Sample]) -> dict[str, Any]:
    """The report of ``kukapick detector eval``."""
    if not samples:
        raise ValueError("evaluate_detector: no samples to evaluate (an mAP over no image is undefined)")
    classes = detector.config.classes
    predictions, targets, seconds = [], [], 0.0
    for sample in samples:
        image = read_rgb(sample.image_path)
        started = time.perf_counter()
        predictions.append(predictions_of(detector, image))
        seconds += time.perf_counter() - started
        targets.append(targets_of(sample, classes))
    report = average_precision(predictions, targets, classes)
    report["counts_score_0.95_iou_0.8"] = count_matches(predictions, targets, classes)
    report["mean_inference_ms"] = 1000 * seconds / len(samples)
    report["images"] = len(samples)
    report["backbone"] = detector.config.backbone
    return report


def plot_pr_curves(report: dict[str, Any], png: Path) -> None:
    """Precision against recall at each reported IoU, one line per class."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    recall = np.linspace(0, 1, 101)
    figure, axes = plt.subplots(1, len(REPORT_IOUS), figsize=(4 * len(REPORT_IOUS), 3.6), sharey=True)
    for axis, (iou, curves) in zip(axes, report["pr_curves"].items()):
        for name, precision in curves.items():
            precision = np.array(precision)
            axis.plot(recall[precision > -1], precision[precision > -1], label=name)
        axis.set(title=f"IoU {iou}: AP {format_ap(report['ap'][iou])}", xlabel="recall", xlim=(0, 1.01),
                 ylim=(0, 1.02))
        axis.grid(alpha=0.3)
    axes[0].set_ylabel("precision")
    axes[0].legend()
    figure.tight_layout()
    save_figure_atomic(figure, Path(png))
