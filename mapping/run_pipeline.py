"""``kukapick pipeline``: the whole chain from nothing, each finished stage reused on a re-run.

1. render a LabelImg dataset from the detector camera;
2. train the detector (the detector preset of the same name; an unfinished run resumes);
3. record the box-to-XY dataset with that detector (4000 samples, over up to 2 processes),
   and 4. fit one 4-6-10-2 MLP per class (best of 5 seeds on the validation split);
5. take a trained DQN (the shipped ``models/dqn_default.zip`` unless ``--dqn``; the pipeline trains none);
6. evaluate pick success over 100 seeded episodes with the detector and mapping in the loop, and, on
   the same seeds, with oracle perception for comparison.

The report holds each stage's wall-clock seconds in ``stage_seconds`` (stages reused from an earlier
run are left out), the CPU they ran on in ``cpu`` and the mapping's test-split errors in ``mapping``.
"""

from __future__ import annotations

import os
import re
import shutil
import time
from pathlib import Path
from typing import Any

from kukapick.io import read_json, write_json_atomic
from kukapick.machine import cpu_model

REPO_ROOT = Path(__file__).resolve().parent.parent
SHIPPED_DQN = REPO_ROOT / "models" / "dqn_default.zip"
PRESETS: dict[str, dict[str, Any]] = {
    "quick": {"images": 1000, "detector_preset": "quick", "mapping_samples": 4000, "episodes": 100},
    "full": {"images": 2000, "detector_preset": "full", "mapping_samples": 4000, "episodes": 100},
}


#: The file a render writes before its first image and removes after ``render.json``.
RENDER_STARTED = ".render_started"


def render_stage(data: Path, images: int) -> bool:
    """Stage 1: render the detector dataset into ``data``, unless a finished render is there (its
    ``render.json``, written last); returns whether it rendered. A render first writes
    ``RENDER_STARTED``: a folder holding it and, without ``render.json``, only a render's files is an
    interrupted render, which :func:`~kukapick.detection.dataset.render_dataset` would refuse to write
    into: rendering is seeded, so it is rendered again from the start. Any other folder is refused, not
    deleted (a user's own LabelImg folder may well hold ``train/000001.png``)."""
    from kukapick.detection.dataset import render_dataset

    marker, started = data / "render.json", data / RENDER_STARTED
    if marker.is_file():
        return False
    if data.exists():
        foreign = next((path for path in sorted(data.rglob("*")) if not _rendered_here(data, path)), None)
        if foreign is not None:  # not ours to delete: a user's own data, say
            raise FileExistsError(f"{data} has no {marker.name} and holds {foreign}, which no render writes: "
                                  "move it, or choose another --workdir")
        if not started.is_file() and any(data.iterdir()):
            raise FileExistsError(f"{data} has no {marker.name} and no {started.name}, which a render writes "
                                  "first: its files are not this command's to delete. Delete the folder if it is "
                                  "an interrupted render, or choose another --workdir")
        print(f"      {data} has no {marker.name} (an interrupted render): rendering it again")
        for path in sorted(data.iterdir(), key=lambda path: path == started):  # the marker last: a Ctrl-C keeps it
            shutil.rmtree(path) if path.is_dir() else path.unlink()
    print(f"[1/6] rendering {images} detector images into {data}")
    data.mkdir(parents=True, exist_ok=True)
    started.touch()
    write_json_atomic(marker, render_dataset(data, images))
    started.unlink()
    return True


def _rendered_here(data: Path, path: Path) -> bool:
    """Whether ``path`` under ``data`` is what :func:`render_stage` writes: :data:`RENDER_STARTED`, the
    split folders, their ``000123.png`` / ``.xml`` files and the atomic writes' temporary files."""
    from kukapick.detection.dataset import SPLITS

    parts = path.relative_to(data).parts
    if len(parts) == 1 and (parts[0] == RENDER_STARTED or re.fullmatch(r"\.render\.json\..+\.tmp(\.json)?", parts[0])):
        return True  # the temporary file of render.json is left by a kill while it was written
    if parts[0] not in SPLITS or len(parts) > 2:
        return False
    return len(parts) == 1 or bool(re.fullmatch(r"\.?\d{6}\.(png|xml)(\..+\.tmp(\.png|\.xml)?)?", parts[1]))


def check_reusable(workdir: Path, preset: str) -> None:
    """Refuse a work folder whose finished stages another preset made: they would be reused as they are
    and the report labelled with ``preset``. Read from what the stages wrote (the render's image count,
    the detector's backbone), so folders from before this check are checked too."""
    from kukapick.detection.presets import PRESETS as DETECTOR_PRESETS

    plan = PRESETS[preset]
    render_marker, detector_config = workdir / "detector_data" / "render.json", workdir / "detector" / "model.json"
    found = []
    images = read_json(render_marker).get("images") if render_marker.is_file() else plan["images"]
    if images != plan["images"]:
        found.append(f"{render_marker} holds {images} images, not {plan['images']}")
    backbone = DETECTOR_PRESETS[plan["detector_preset"]]["backbone"]
    built = read_json(detector_config).get("backbone") if detector_config.is_file() else backbone
    if built != backbone:
        found.append(f"{detector_config} is a {built} detector, not {backbone}")
    if found:
        raise ValueError(f"{workdir} holds another preset's stages, which --preset {preset} would reuse: "
                         f"{'; '.join(found)}. Choose another --workdir")


def run_pipeline(preset: str, workdir: Path, json_path: Path | None = None, dqn: Path = SHIPPED_DQN) -> dict[str, Any]:
    from kukapick.agents.evaluate import evaluate, load_policy
    from kukapick.detection.presets import PRESETS as DETECTOR_PRESETS
    from kukapick.detection.train import DetectorTrainSettings, train_detector
    from kukapick.mapping.box_to_xy import MappingTrainSettings, record_dataset, train_mapping

    if preset not in PRESETS:
        raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {preset!r}")
    plan = PRESETS[preset]
    workdir = Path(workdir)
    data, detector, mapping_file, mapping = (workdir / "detector_data", workdir / "detector",
                                             workdir / "mapping_data.npz", workdir / "mapping")
    load_policy(Path(dqn))  # a file that is no KukaPick DQN fails now, not after half an hour of stages
    check_reusable(workdir, preset)
    stage_seconds: dict[str, float] = {}
    clock = time.perf_counter()

    def finished(stage: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        stage_seconds[stage] = round(now - clock, 1)
        clock = now

    if render_stage(data, plan["images"]):
        finished("render_dataset")
    if not (detector / "train_summary.json").is_file():
        print(f"[2/6] training the detector ({plan['detector_preset']} preset) in {detector}")
        train_detector(DetectorTrainSettings(data_dir=data, out_dir=detector, classes=["duck", "ball"],
                                             resume=(detector / "last.pth").is_file(),
                                             **DETECTOR_PRESETS[plan["detector_preset"]]))
        finished("train_detector")
    if not mapping_file.is_file():
        print(f"[3/6] recording {plan['mapping_samples']} box-to-XY samples")
        record_dataset(detector, plan["mapping_samples"], mapping_file, workers=min(2, os.cpu_count() or 1))
        finished("record_mapping_dataset")
    if not (mapping / "mapping.pth").is_file():
        print("[4/6] fitting the box-to-XY MLP")
        train_mapping(MappingTrainSettings(mapping_file, mapping))
        finished("train_mapping")
    print(f"[5/6] DQN: {dqn}")
    print(f"[6/6] evaluating {plan['episodes']} episodes with the vision pipeline, then with the oracle")
    clock = time.perf_counter()
    report, _ = evaluate(dqn, episodes=plan["episodes"], perception="detector",
                         perception_options={"detector": str(detector), "mapping": str(mapping)}, progress=True)
    finished("evaluate_detector")
    oracle, _ = evaluate(dqn, episodes=plan["episodes"], perception="oracle", progress=True)
    finished("evaluate_oracle")
    report["oracle_successes_same_seeds"] = oracle["successes"]
    report["preset"] = preset
    report["stage_seconds"] = stage_seconds
    report["cpu"] = cpu_model()  # the stage times are this CPU's, and so is training's floating-point order
    mapping_report = read_json(mapping / "report.json") if (mapping / "report.json").is_file() else {}
    if "mlp" in mapping_report:
        report["mapping"] = {"samples": mapping_report["samples"], "per_class_models": mapping_report.get("per_class_models", False),
                             **{k: mapping_report["mlp"][k] for k in ("median_m", "p95_m", "max_m")}}
    for path in filter(None, (workdir / "pipeline_report.json", json_path)):
        write_json_atomic(path, report)
    return report
