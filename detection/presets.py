"""Detector training presets (kept free of torch imports so the CLI starts fast)."""

from typing import Any

#: Training presets; command-line options override single fields. Sizes are the model's internal
#: rescale of the 640x480 detector camera (px); DetectorConfig cuts torchvision's proposal and sampling
#: counts for CPU speed.
PRESETS: dict[str, dict[str, Any]] = {
    "quick": {"backbone": "tiny", "epochs": 6, "batch_size": 4, "learning_rate": 0.02,
              "min_size": 480, "max_size": 640},
    "full": {"backbone": "resnet50", "epochs": 12, "batch_size": 2, "learning_rate": 0.01,
             "min_size": 480, "max_size": 640},
}
