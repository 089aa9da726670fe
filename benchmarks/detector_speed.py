"""CPU inference ms per 640x480 detector-camera image for each detector backbone, in one run, and each
backbone's time as a ratio of ResNet-50's (torchvision's standard Faster R-CNN, which detecto builds).

    python benchmarks/detector_speed.py [--repeats 5] [--json runs/bench/detector_speed.json]

Weights do not change the cost, so untrained models of each architecture are timed, with the
sizes of their presets (480x640 for all three here) and our reduced proposal counts.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import gymnasium as gym
import torch

import kukapick  # noqa: F401
from kukapick.detection.model import BACKBONES, Detector, DetectorConfig, build_model
from kukapick.envs import DETECTOR_CAMERA
from kukapick.io import write_json_atomic
from kukapick.machine import cpu_and_cores


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json", default="runs/bench/detector_speed.json")  # docs/results/ only when asked
    args = parser.parse_args()
    env = gym.make("KukaPick-v0")
    env.reset(seed=0)
    image = env.unwrapped.render_camera_frame(DETECTOR_CAMERA).rgb
    env.close()
    results = {}
    for backbone in BACKBONES:
        config = DetectorConfig(classes=["duck", "ball"], backbone=backbone, min_size=480, max_size=640)
        detector = Detector(build_model(config), config)
        detector.predict(image)  # warm-up
        times = []
        for _ in range(args.repeats):
            started = time.perf_counter()
            detector.predict(image)
            times.append(1000 * (time.perf_counter() - started))
        results[backbone] = statistics.median(times)
        print(f"{backbone:13s} {results[backbone]:7.1f} ms per 640x480 image (median of {args.repeats}), "
              f"{results[backbone] / results['resnet50']:.2f}x ResNet-50's")
    write_json_atomic(Path(args.json), {"machine": cpu_and_cores(), "threads": torch.get_num_threads(),
                                        "ms_per_image": results})
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
