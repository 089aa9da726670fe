import json

import numpy as np
import pytest

from kukapick.agents.evaluate import evaluate
from kukapick.agents.train_dqn import TrainSettings, train
from kukapick.detection.model import DetectorConfig, build_model, save_model
from kukapick.mapping.box_to_xy import BoxToXY


@pytest.fixture(scope="module")
def tiny_models(tmp_path_factory):
    root = tmp_path_factory.mktemp("pipeline")
    config = DetectorConfig(classes=["duck", "ball"], backbone="tiny", min_size=64, max_size=96)
    save_model(build_model(config), config, root / "detector" / "model.pth")
    mapping = BoxToXY()
    rng = np.random.default_rng(0)
    mapping.fit_normalisation(rng.uniform(0, 640, (100, 4)).astype(np.float32),
                              rng.uniform([0.5, -0.05], [0.75, 0.2], (100, 2)).astype(np.float32))
    mapping.save(root / "mapping" / "mapping.pth")
    train(TrainSettings(out_dir=root / "dqn", timesteps=60, overrides=("learning_starts=30", "buffer_size=200"),
                        eval_every_steps=1000, progress=False, device="cpu"))
    return root


def run(tiny_models, **options):
    return evaluate(tiny_models / "dqn" / "model.zip", episodes=2, perception="detector",
                    perception_options={"detector": str(tiny_models / "detector"),
                                        "mapping": str(tiny_models / "mapping"), "redetect_every": 5, **options})


def test_pipeline_runs_end_to_end_and_reports_every_field(tiny_models):
    report, rows = run(tiny_models, score_threshold=0.0)
    assert report["episodes"] == 2 and len(rows) == 2
    assert set(report["stage_ms_per_step"]) == {"render", "detect", "map", "policy", "physics"}
    assert all(report["stage_ms_per_step"][stage] > 0 for stage in ("render", "detect", "policy", "physics"))
    assert set(report["failures"]) == {"missed_detection", "mapping_error", "failed_grasp", "timeout"}
    assert sum(report["failures"].values()) == 2 - report["successes"]
    assert all(row["mapping_error_m"] >= 0 for row in rows)


def test_a_missing_detection_is_reported_not_a_crash(tiny_models):
    report, rows = run(tiny_models, score_threshold=1.01)  # no box can score above 1
    assert report["failures"]["missed_detection"] == 2
    assert all(row["failure_cause"] == "missed_detection" for row in rows)


def test_detector_perception_needs_its_models(tiny_models):
    with pytest.raises(ValueError, match="--mapping"):
        evaluate(tiny_models / "dqn" / "model.zip", episodes=1, perception="detector",
                 perception_options={"detector": str(tiny_models / "detector")})


def test_a_detector_or_mapping_without_a_class_the_env_targets_is_refused_before_any_episode(tiny_models, tmp_path):
    from kukapick.mapping.box_to_xy import MappingSet
    from kukapick.mapping.pipeline import VisionPerception

    MappingSet({"duck": BoxToXY()}).save(tmp_path / "duck_mapping" / "mapping.pth")
    with pytest.raises(ValueError, match=r"duck_mapping: the mapping has no ball class \(it has \['duck'\]\)"):
        VisionPerception(tiny_models / "detector", tmp_path / "duck_mapping")
    config = DetectorConfig(classes=["duck"], backbone="tiny", min_size=64, max_size=96)
    save_model(build_model(config), config, tmp_path / "duck_detector" / "model.pth")
    with pytest.raises(ValueError, match="duck_detector: the detector has no ball class"):
        VisionPerception(tmp_path / "duck_detector", tiny_models / "mapping")


def test_the_render_stage_renders_an_interrupted_render_again_and_reuses_a_finished_one(tmp_path):
    from kukapick.mapping.run_pipeline import render_stage

    data = tmp_path / "detector_data"
    (data / "train").mkdir(parents=True)
    (data / ".render_started").touch()                              # what an interrupted render leaves
    (data / "train" / "000000.xml").write_text("<annotation/>")
    (data / "train" / ".000001.png.k2j4.tmp.png").write_bytes(b"")  # its atomic writes' temporary files
    (data / ".render.json.x8q1.tmp.json").write_bytes(b"")
    assert render_stage(data, 3)
    assert len(list(data.glob("*/*.png"))) == 3 and (data / "render.json").is_file()
    assert not (data / ".render_started").exists()
    written = {path: path.stat().st_mtime_ns for path in data.glob("*/*")}
    assert not render_stage(data, 3)                               # finished: reused as it is
    assert {path: path.stat().st_mtime_ns for path in data.glob("*/*")} == written


def test_the_render_stage_deletes_no_folder_it_did_not_render(tmp_path):
    from kukapick.mapping.run_pipeline import render_stage

    data = tmp_path / "detector_data"
    (data / "train").mkdir(parents=True)
    (data / "train" / "000000.xml").write_text("<annotation/>")
    (data / "NOTES.txt").write_text("mine")
    with pytest.raises(FileExistsError, match=r"detector_data has no render.json and holds .*NOTES.txt, which no render"):
        render_stage(data, 3)
    assert (data / "NOTES.txt").read_text() == "mine" and (data / "train" / "000000.xml").is_file()
    (data / "NOTES.txt").unlink()  # left: a user's LabelImg folder named as a render names its files
    with pytest.raises(FileExistsError, match=r"detector_data has no render.json and no .render_started"):
        render_stage(data, 3)
    assert (data / "train" / "000000.xml").read_text() == "<annotation/>"


def test_a_work_folder_of_another_preset_is_refused_not_reused(tmp_path):
    from kukapick.mapping.run_pipeline import check_reusable

    (tmp_path / "detector_data").mkdir()
    (tmp_path / "detector_data" / "render.json").write_text(json.dumps({"images": 1000}))
    (tmp_path / "detector").mkdir()
    (tmp_path / "detector" / "model.json").write_text(json.dumps({"backbone": "tiny"}))
    check_reusable(tmp_path, "quick")  # its own preset's stages
    with pytest.raises(ValueError, match=r"holds another preset's stages, which --preset full would reuse: .*"
                                         r"1000 images, not 2000; .*a tiny detector, not resnet50"):
        check_reusable(tmp_path, "full")


@pytest.fixture
def fake_stages(monkeypatch):
    """run_pipeline's stage functions replaced by recorders that write only what a later stage or a
    re-run looks for; returns the calls, in order."""
    import kukapick.agents.evaluate as agents_evaluate
    import kukapick.detection.dataset as detection_dataset
    import kukapick.detection.train as detection_train
    import kukapick.mapping.box_to_xy as box_to_xy

    calls = []

    def render_dataset(data, images):
        calls.append(("render_dataset", images))
        data.mkdir(parents=True, exist_ok=True)
        return {"images": images}  # render_stage writes it as render.json, which check_reusable reads

    def train_detector(settings):
        calls.append(("train_detector", settings.resume))
        settings.out_dir.mkdir(parents=True, exist_ok=True)
        (settings.out_dir / "model.json").write_text(json.dumps({"backbone": settings.backbone}))  # check_reusable reads it
        (settings.out_dir / "train_summary.json").write_text("{}")

    def record_dataset(detector, samples, out_file, workers):
        calls.append(("record_mapping_dataset", samples))
        out_file.write_bytes(b"")

    def train_mapping(settings):
        calls.append(("train_mapping",))
        settings.out_dir.mkdir(parents=True)
        (settings.out_dir / "mapping.pth").write_bytes(b"")

    def evaluate(dqn, episodes, perception, perception_options=None, progress=False):
        calls.append(("evaluate", perception))
        return {"successes": 9 if perception == "detector" else 10}, []

    monkeypatch.setattr(agents_evaluate, "load_policy", lambda path: None)
    monkeypatch.setattr(agents_evaluate, "evaluate", evaluate)
    monkeypatch.setattr(detection_dataset, "render_dataset", render_dataset)
    monkeypatch.setattr(detection_train, "train_detector", train_detector)
    monkeypatch.setattr(box_to_xy, "record_dataset", record_dataset)
    monkeypatch.setattr(box_to_xy, "train_mapping", train_mapping)
    return calls


EVALUATIONS = [("evaluate", "detector"), ("evaluate", "oracle")]


def test_the_pipeline_runs_its_stages_in_order_and_a_rerun_reuses_every_finished_one(fake_stages, tmp_path):
    from kukapick.mapping.run_pipeline import run_pipeline

    report = run_pipeline("quick", tmp_path / "work", json_path=tmp_path / "copy.json")
    assert fake_stages == [("render_dataset", 1000), ("train_detector", False), ("record_mapping_dataset", 4000),
                           ("train_mapping",), *EVALUATIONS]
    assert list(report["stage_seconds"]) == ["render_dataset", "train_detector", "record_mapping_dataset",
                                             "train_mapping", "evaluate_detector", "evaluate_oracle"]
    assert (report["preset"], report["successes"], report["oracle_successes_same_seeds"]) == ("quick", 9, 10)
    assert json.loads((tmp_path / "work" / "pipeline_report.json").read_text()) == report
    assert json.loads((tmp_path / "copy.json").read_text()) == report
    fake_stages.clear()
    again = run_pipeline("quick", tmp_path / "work")
    assert fake_stages == EVALUATIONS  # only the evaluations run again; reused stages are not timed
    assert list(again["stage_seconds"]) == ["evaluate_detector", "evaluate_oracle"]
    assert json.loads((tmp_path / "work" / "pipeline_report.json").read_text()) == again


def test_an_interrupted_detector_training_resumes_from_its_last_checkpoint(fake_stages, tmp_path):
    from kukapick.mapping.run_pipeline import run_pipeline

    (tmp_path / "detector").mkdir()
    (tmp_path / "detector" / "last.pth").write_bytes(b"")  # what a killed training leaves, with no train_summary.json
    run_pipeline("quick", tmp_path)
    assert ("train_detector", True) in fake_stages


def test_a_work_folder_of_another_preset_is_refused_before_any_stage_runs(fake_stages, tmp_path):
    from kukapick.mapping.run_pipeline import run_pipeline

    run_pipeline("quick", tmp_path)
    fake_stages.clear()
    with pytest.raises(ValueError, match="holds another preset's stages, which --preset full would reuse"):
        run_pipeline("full", tmp_path)
    assert fake_stages == []
    assert json.loads((tmp_path / "pipeline_report.json").read_text())["preset"] == "quick"  # the report stays
