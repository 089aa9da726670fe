"""Faster R-CNN detectors (torchvision), their weights, checkpoints and the prediction API.

Why torchvision directly and not detecto: detecto 1.2.2 is used only as a *format*. Its model is
torchvision's Faster R-CNN with a replaced box predictor and ``["__background__"] + classes`` as
labels, and ``Model.save`` writes the plain ``state_dict``; we keep exactly that layout, so a
``model.pth`` saved by detecto loads here (``Detector.load(path, classes=[...])``), and one of our
ResNet-50 models loads in ``detecto.core.Model.load`` (detecto builds only that backbone; it then
feeds the model ImageNet-normalised images rescaled to 800 px, so its predictions differ from ours).
Everything else of detecto is left out because of its defects on today's stack: building its model
downloads weights even with ``pretrained=False`` (it never passes ``weights_backbone``), its
``Dataset`` breaks under pandas 3 and drops images without objects, file order is unsorted, images
are normalised twice (its ImageNet ``Normalize`` and then torchvision's), and validation runs in
train mode. Our checkpoints record how inputs are normalised: a bare detecto file is assumed to want
detecto's double normalisation, which we reproduce for it alone.

Weights never come from the network: ``none`` trains from scratch; ``coco`` / ``imagenet`` load
torchvision's own files from the local torch hub cache (``torch.hub.get_dir()/checkpoints``), with an
error naming the expected file when it is absent; a path loads a checkpoint of ours (``model.pth`` or
its run folder; the box predictor's rows go by class name, see ``_predictor_for``), a detecto file or
a torchvision state dict. Every file is read with ``torch.load(..., weights_only=True)``.
"""

from __future__ import annotations

from dataclasses import MISSING, asdict, dataclass, field, fields
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torchvision.models.detection import FasterRCNN
from torchvision.models.detection.anchor_utils import AnchorGenerator
from torchvision.models.detection.backbone_utils import mobilenet_backbone, resnet_fpn_backbone
from torchvision.models.detection.faster_rcnn import FastRCNNPredictor
from torchvision.ops.misc import FrozenBatchNorm2d

from kukapick.io import load_torch_file, read_json, save_atomic, write_json_atomic

BACKBONES = ("resnet50", "mobilenet_v3", "tiny")
#: torchvision's file names in the hub cache, by (backbone, weights).
HUB_FILES = {
    ("resnet50", "coco"): "fasterrcnn_resnet50_fpn_coco-258fb6c6.pth",
    ("resnet50", "imagenet"): "resnet50-0676ba61.pth",
    ("mobilenet_v3", "coco"): "fasterrcnn_mobilenet_v3_large_fpn-fb6a3cc7.pth",
    ("mobilenet_v3", "imagenet"): "mobilenet_v3_large-8738ca79.pth",
}
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
#: State-dict prefix of the box predictor, the only class-specific part of the model.
PREDICTOR = "roi_heads.box_predictor."


@dataclass
class DetectorConfig:
    """What it takes to rebuild a detector: stored as ``model.json`` beside ``model.pth``."""

    classes: list[str]
    backbone: str = "resnet50"
    #: Image rescaling inside the model (torchvision's GeneralizedRCNNTransform), pixels.
    min_size: int = 480
    max_size: int = 640
    #: "frozen" (FrozenBatchNorm2d, as pretrained torchvision and detecto models) or "batch".
    norm: str = "batch"
    #: FrozenBatchNorm2d's epsilon: torchvision sets 0 for its ResNet-50 COCO weights (not for its
    #: MobileNet ones), and detecto inherits that.
    frozen_norm_eps: float = 1e-5
    #: "torchvision" (inputs in [0, 1]) or "detecto" (ImageNet-normalised before torchvision's own).
    input_normalisation: str = "torchvision"
    #: Proposal and sampling counts, far below torchvision's (2000/1000 proposals, 512 samples): a
    #: scene holds two objects and a few distractors, and the box head's cost grows with each count.
    rpn_post_nms_top_n_train: int = 500
    rpn_pre_nms_top_n_test: int = 500
    rpn_post_nms_top_n_test: int = 100
    box_batch_size_per_image: int = 64
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.backbone not in BACKBONES:
            raise ValueError(f"backbone must be one of {BACKBONES}, got {self.backbone!r}")
        if not self.classes:
            raise ValueError("a detector needs at least one class")
        if len(set(self.classes)) != len(self.classes) or "__background__" in self.classes:
            raise ValueError(f"classes must be distinct names other than __background__, got {self.classes}")


def read_config(path: Path) -> DetectorConfig:
    """A ``model.json``; a missing or unknown key, or a bad value, is a ValueError naming the file."""
    data = read_json(path)
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object of detector settings, got {type(data).__name__}")
    known = {f.name for f in fields(DetectorConfig)}
    required = {f.name for f in fields(DetectorConfig) if f.default is MISSING and f.default_factory is MISSING}
    problems = []
    if missing := sorted(required - data.keys()):
        problems.append(f"missing key(s) {missing}")
    if unknown := sorted(data.keys() - known):
        problems.append(f"unknown key(s) {unknown} (known: {sorted(known)})")
    if problems:
        raise ValueError(f"{path} is not a detector config: {'; '.join(problems)}")
    try:
        return DetectorConfig(**data)
    except ValueError as error:
        raise ValueError(f"{path}: {error}") from error


def weights_file(path: Path) -> Path:
    """``path`` itself, or ``path/model.pth`` for a run folder; a mapping run's folder is named as such."""
    path = Path(path)
    if path.is_dir() and not (path / "model.pth").exists() and (path / "mapping.pth").exists():
        raise FileNotFoundError(f"{path} is a box-to-XY mapping run (it holds mapping.pth), not a detector run")
    return path / "model.pth" if path.is_dir() else path


def build_model(config: DetectorConfig, num_classes: int | None = None) -> FasterRCNN:
    """An untrained Faster R-CNN for ``config`` (``num_classes`` includes the background)."""
    frozen = config.norm == "frozen"
    norm_layer = partial(FrozenBatchNorm2d, eps=config.frozen_norm_eps) if frozen else nn.BatchNorm2d
    kwargs = {"min_size": config.min_size, "max_size": config.max_size,
              "rpn_post_nms_top_n_train": config.rpn_post_nms_top_n_train,
              "rpn_pre_nms_top_n_test": config.rpn_pre_nms_top_n_test,
              "rpn_post_nms_top_n_test": config.rpn_post_nms_top_n_test,
              "box_batch_size_per_image": config.box_batch_size_per_image}
    num_classes = num_classes or len(config.classes) + 1
    if config.backbone == "resnet50":
        features = resnet_fpn_backbone(backbone_name="resnet50", weights=None, norm_layer=norm_layer,
                                       trainable_layers=3 if frozen else 5)
        return FasterRCNN(features, num_classes, **kwargs)
    if config.backbone == "tiny":
        return _tiny_faster_rcnn(num_classes, kwargs)
    features = mobilenet_backbone(backbone_name="mobilenet_v3_large", weights=None, fpn=True,
                                  norm_layer=norm_layer, trainable_layers=3 if frozen else 6)
    # torchvision's MobileNet anchors start at 32 px; at the quick preset's 320 px rescale the objects
    # are about 27 px across, too small to overlap a 32 px anchor by the RPN's 0.7 IoU. (COCO weights'
    # RPN learned its box offsets on those larger anchors; fine-tuning relearns them.)
    anchors = AnchorGenerator(((16, 32, 64, 128, 256),) * 3, ((0.5, 1.0, 2.0),) * 3)
    return FasterRCNN(features, num_classes, rpn_anchor_generator=anchors, **kwargs)


def _tiny_faster_rcnn(num_classes: int, kwargs: dict[str, Any]) -> FasterRCNN:
    """Faster R-CNN on a five-layer CNN (stride 8, 128 channels) with a 256-wide box head.

    For training from scratch on a CPU: MobileNetV3-FPN from scratch reached only validation mAP 0.17
    (AP@0.8 0.00) after 2 epochs at 320 px here (``docs/results/run_detector_mobilenet_partial.json``), since
    a pretrained backbone is out of reach; this one does a step several times faster on the simple
    rendered scenes. It has no pretrained weights (``--weights none`` only).
    """
    from torchvision.models.detection.faster_rcnn import TwoMLPHead
    from torchvision.ops import MultiScaleRoIAlign

    def block(c_in: int, c_out: int, stride: int) -> list[nn.Module]:
        return [nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True)]

    features = nn.Sequential(*block(3, 32, 2), *block(32, 64, 2), *block(64, 64, 1), *block(64, 128, 2),
                             *block(128, 128, 1))
    features.out_channels = 128
    anchors = AnchorGenerator(((16, 32, 64),), ((0.5, 1.0, 2.0),))
    roi_pool = MultiScaleRoIAlign(["0"], output_size=7, sampling_ratio=2)
    return FasterRCNN(features, rpn_anchor_generator=anchors, box_roi_pool=roi_pool,
                      box_head=TwoMLPHead(128 * 7 * 7, 256), box_predictor=FastRCNNPredictor(256, num_classes),
                      **kwargs)


def hub_weights_path(backbone: str, weights: str) -> Path:
    """Where torchvision keeps (and we look for) a pretrained file; an error names it if absent."""
    if (backbone, weights) not in HUB_FILES:
        raise ValueError(f"there are no {weights} weights for the {backbone} backbone; use --weights none")
    path = Path(torch.hub.get_dir()) / "checkpoints" / HUB_FILES[(backbone, weights)]
    if not path.is_file():
        raise FileNotFoundError(
            f"--weights {weights} needs torchvision's file {path.name} in {path.parent} (it is never "
            f"downloaded here); copy it there, set TORCH_HOME, or use --weights none"
        )
    return path


def load_state_dict_file(path: Path) -> dict[str, torch.Tensor]:
    """A state dict from a .pth file, unpickled safely; our resume checkpoints hold it under 'model'."""
    return _read_weights(path)[0]


def _read_weights(path: Path) -> tuple[dict[str, torch.Tensor], DetectorConfig | None]:
    """:func:`load_state_dict_file`'s state dict, and the config a training checkpoint of ours (a run's
    ``last.pth``) holds beside it (None for any other file)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"weights file not found: {path}")
    state = load_torch_file(path, "a torch weights file")
    saved = None
    if isinstance(state, dict) and "model" in state and isinstance(state["model"], dict):
        saved, state = state.get("config"), state["model"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"{path} does not hold a state dict of tensors")
    if not isinstance(saved, dict):
        return state, None
    try:
        return state, DetectorConfig(**saved)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{path}: its saved config is not a detector config ({error})") from None


def initial_model(config: DetectorConfig, weights: str) -> FasterRCNN:
    """The model training starts from: ``none``, ``coco``, ``imagenet``, or a weights file or run folder."""
    if weights == "none":
        return build_model(config)
    if weights == "coco":
        # torchvision overwrites the epsilon with 0 only for fasterrcnn_resnet50_fpn's COCO weights.
        config.norm, config.frozen_norm_eps = "frozen", 0.0 if config.backbone == "resnet50" else 1e-5
        model = build_model(config, num_classes=91)
        model.load_state_dict(load_state_dict_file(hub_weights_path(config.backbone, "coco")))
        in_features = model.roi_heads.box_predictor.cls_score.in_features
        model.roi_heads.box_predictor = FastRCNNPredictor(in_features, len(config.classes) + 1)
        return model
    if weights == "imagenet":
        config.norm = "frozen"
        model = build_model(config)
        state = load_state_dict_file(hub_weights_path(config.backbone, "imagenet"))
        if config.backbone == "mobilenet_v3":  # the detector's body is the classifier's .features
            state = {k.removeprefix("features."): v for k, v in state.items() if k.startswith("features.")}
        missing, _ = model.backbone.body.load_state_dict(state, strict=False)
        if missing:
            raise ValueError(f"ImageNet weights do not fit the {config.backbone} backbone: missing {missing[:5]}")
        return model
    path = weights_file(Path(weights))
    state, checkpoint_config = _read_weights(path)
    meta = path.with_suffix(".json")
    source = read_config(meta) if meta.is_file() else checkpoint_config
    source_classes = None
    if source is not None:  # one of our files: it says its classes and how its norm layers were built
        config.norm, config.frozen_norm_eps = source.norm, source.frozen_norm_eps
        source_classes = source.classes
    else:  # save_model leaves BatchNorm's step counters out, so only a bare file can be judged by them
        config.norm = "batch" if any(k.endswith("num_batches_tracked") for k in state) else "frozen"
    model = build_model(config)
    _load_matching(model, state, path, config.classes, source_classes)
    return model


def load_weights(model: nn.Module, state: dict[str, torch.Tensor], source: Path) -> None:
    """Load a full state dict; only BatchNorm's step counters (never saved, see :func:`save_model`) may lack."""
    missing, unexpected = model.load_state_dict(state, strict=False)
    missing = [k for k in missing if not k.endswith("num_batches_tracked")]
    if missing or unexpected:
        raise ValueError(f"{source} does not fit this detector: missing {missing[:3]}, unexpected {unexpected[:3]}")


def _load_matching(model: nn.Module, state: dict[str, torch.Tensor], source: Path, classes: list[str],
                   source_classes: list[str] | None) -> None:
    """Load ``state`` into ``model`` (built for ``classes``), its box predictor as :func:`_predictor_for` gives it."""
    own = model.state_dict()
    body = {k: v for k, v in state.items() if k in own and not k.startswith(PREDICTOR)}
    missing = [k for k in own if k not in body and not k.startswith(PREDICTOR)
               and not k.endswith("num_batches_tracked")]
    if missing:
        raise ValueError(f"{source} does not fit a {model.__class__.__name__} of this backbone: "
                         f"missing {missing[:5]}{' ...' if len(missing) > 5 else ''}")
    model.load_state_dict({**own, **body, **_predictor_for(own, state, source, classes, source_classes)})


def _predictor_for(own: dict[str, torch.Tensor], state: dict[str, torch.Tensor], source: Path,
                   classes: list[str], source_classes: list[str] | None) -> dict[str, torch.Tensor]:
    """The box predictor's tensors of ``state`` for ``classes``, by class name when ``source_classes`` is known.

    ``cls_score`` has one row per label and ``bbox_pred`` a block of 4 (0 is the background, then the
    classes in order): a class both runs know takes its row(s) from the source, whatever its position;
    a class the source lacks keeps ``own``'s fresh initialisation. A bare file's class order is unknown:
    its predictor is taken as it is when its shapes fit, else left out. Each change is printed as a note.
    """
    keys = [k for k in own if k.startswith(PREDICTOR)]
    if source_classes is None:
        if all(k in state and state[k].shape == own[k].shape for k in keys):
            return {k: state[k] for k in keys}
        print(f"note: {source} predicts other classes; its box predictor was not loaded")
        return {}
    labels, source_labels = len(classes) + 1, len(source_classes) + 1
    for k in keys:
        expected = (source_labels * (own[k].shape[0] // labels), *own[k].shape[1:])
        if k not in state or tuple(state[k].shape) != expected:
            found = f"has shape {tuple(state[k].shape)}" if k in state else "is absent"
            raise ValueError(f"{source}: {k} {found}, but the classes {source_classes} of "
                             f"{source.with_suffix('.json').name} need {expected}")
    shared = [name for name in classes if name in source_classes]
    if not shared:
        print(f"note: {source} was trained for {source_classes}, no class of {classes}; its box predictor was not "
              f"loaded")
        return {}
    fresh = [name for name in classes if name not in shared]
    unused = [name for name in source_classes if name not in shared]
    if fresh or unused:
        print(f"note: {source} was trained for {source_classes}: its box predictor keeps {shared}"
              + (f", {fresh} start from a fresh initialisation" if fresh else "")
              + (f", {unused} are dropped" if unused else ""))
    elif classes != source_classes:
        print(f"note: {source} was trained for {source_classes}; its box predictor was reordered for {classes}")
    # Our label -> the source's label for the same name; the background (0) is the background.
    rows = {0: 0, **{i + 1: source_classes.index(name) + 1 for i, name in enumerate(classes) if name in shared}}
    predictor = {}
    for k in keys:
        width = own[k].shape[0] // labels  # 1 row per label in cls_score, 4 in bbox_pred
        mine = own[k].clone().reshape(labels, width, *own[k].shape[1:])
        theirs = state[k].reshape(source_labels, width, *own[k].shape[1:])
        for ours, their in rows.items():
            mine[ours] = theirs[their]
        predictor[k] = mine.reshape(own[k].shape)
    return predictor


@dataclass(frozen=True)
class Detections:
    """Detections in one image: boxes (N, 4) xyxy pixels, class names, scores in [0, 1]."""

    boxes_xyxy: np.ndarray
    labels: list[str]
    scores: np.ndarray

    def best(self, name: str) -> np.ndarray | None:
        """The highest-scoring box of class ``name``, or None."""
        for box, label in zip(self.boxes_xyxy, self.labels):  # torchvision sorts by score
            if label == name:
                return box
        return None

    def to_json(self) -> list[dict[str, Any]]:
        return [{"label": label, "score": round(float(score), 4), "box_xyxy": [round(float(v), 1) for v in box]}
                for box, label, score in zip(self.boxes_xyxy, self.labels, self.scores)]


class Detector:
    """A trained detector: ``Detector.load(run_dir)`` then ``detector.predict(rgb)``."""

    def __init__(self, model: FasterRCNN, config: DetectorConfig, device: str = "cpu") -> None:
        self.model = model.to(device).eval()
        self.config = config
        self.device = torch.device(device)

    @classmethod
    def load(cls, path: Path, classes: list[str] | None = None, device: str = "cpu") -> Detector:
        """From a run folder or ``model.pth`` (with ``model.json`` beside it), or a bare detecto file.

        A bare file has no ``model.json``: pass ``classes`` (in detecto's order); it is taken to be
        detecto's ResNet-50 with its double input normalisation.
        """
        weights = weights_file(path)
        meta = weights.with_suffix(".json")
        state = load_state_dict_file(weights)
        if meta.is_file():
            config = read_config(meta)
            if classes and classes != config.classes:
                raise ValueError(f"{weights} was trained for {config.classes}, not {classes}")
        elif classes:
            norm = "batch" if any(k.endswith("num_batches_tracked") for k in state) else "frozen"
            # detecto builds torchvision's model with all of torchvision's defaults: reproduce them. Its default
            # Model(pretrained=True) starts from COCO, whose frozen norm has eps 0; a file trained from
            # Model(pretrained=False) (ImageNet backbone, eps 1e-5) is read with 0 too, a slight difference.
            config = DetectorConfig(classes=list(classes), norm=norm, input_normalisation="detecto",
                                    min_size=800, max_size=1333, frozen_norm_eps=0.0,
                                    rpn_post_nms_top_n_train=2000, rpn_pre_nms_top_n_test=1000,
                                    rpn_post_nms_top_n_test=1000, box_batch_size_per_image=512)
        else:
            raise ValueError(f"{weights} has no {meta.name} beside it; pass the classes it was trained on")
        model = build_model(config)
        expected = model.roi_heads.box_predictor.cls_score.out_features
        found = state.get("roi_heads.box_predictor.cls_score.weight")
        if found is not None and found.shape[0] != expected:
            raise ValueError(f"{weights} predicts {found.shape[0] - 1} classes, not the {len(config.classes)} "
                             f"given ({config.classes})")
        load_weights(model, state, weights)
        return cls(model, config, device)

    def to_tensor(self, rgb: np.ndarray) -> torch.Tensor:
        """(H, W, 3) uint8 RGB -> the (3, H, W) float tensor this model was trained on."""
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"expected an (H, W, 3) uint8 RGB image, got {rgb.shape} {rgb.dtype}")
        tensor = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).float().div_(255.0)
        if self.config.input_normalisation == "detecto":
            mean = torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
            std = torch.tensor(IMAGENET_STD).view(3, 1, 1)
            tensor = (tensor - mean) / std
        return tensor

    @torch.no_grad()
    def predict(self, rgb: np.ndarray, score_threshold: float = 0.5) -> Detections:
        """Detections in one RGB image above ``score_threshold``, best first."""
        self.model.eval()  # the training loop shares this model and switches it back to train()
        output = self.model([self.to_tensor(rgb).to(self.device)])[0]
        keep = output["scores"] >= score_threshold
        labels = [self.config.classes[int(i) - 1] for i in output["labels"][keep]]
        return Detections(output["boxes"][keep].cpu().numpy(), labels, output["scores"][keep].cpu().numpy())

    def save(self, run_dir: Path) -> None:
        """``model.pth`` (plain state dict, detecto-compatible) and ``model.json``, both atomically."""
        save_model(self.model, self.config, Path(run_dir) / "model.pth")


def save_model(model: nn.Module, config: DetectorConfig, weights_path: Path) -> None:
    """Write the state dict and its config; BatchNorm's step counters are left out so detecto loads it."""
    weights_path = Path(weights_path)
    state = {k: v for k, v in model.state_dict().items() if not k.endswith("num_batches_tracked")}
    save_atomic(lambda temporary: torch.save(state, temporary), weights_path)
    write_json_atomic(weights_path.with_suffix(".json"), asdict(config))
