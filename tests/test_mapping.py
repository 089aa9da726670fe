import io

import numpy as np
import pytest
import torch

from kukapick.mapping.box_to_xy import (BoxToXY, MappingSet, MappingTrainSettings, load_dataset, split_indices,
                                        train_mapping)
from kukapick.mapping.pipeline import placement_centre


def synthetic_dataset(path, n=600, seed=0, duck_offset_m=0.0):
    """Boxes whose centre maps affinely to table (x, y): what the MLP must learn; the ducks' true
    (x, y) sit ``duck_offset_m`` further along +x, an offset only a per-class model can know."""
    rng = np.random.default_rng(seed)
    centre = rng.uniform([150, 120], [490, 360], size=(n, 2))
    half = rng.uniform(15, 30, size=(n, 1))
    boxes = np.hstack([centre - half, centre + half]).astype(np.float32)
    xy = (centre @ np.array([[0.0, -0.0011], [-0.0012, 0.0]]) + [0.9, 0.45]).astype(np.float32)
    classes = np.array(["duck", "ball"] * (n // 2))
    xy[classes == "duck", 0] += duck_offset_m
    buffer = io.BytesIO()
    np.savez_compressed(buffer, boxes_xyxy=boxes, xy_m=xy, classes=classes, scales=np.ones(n, np.float32))
    path.write_bytes(buffer.getvalue())
    return boxes, xy


def test_normalisation_statistics_round_trip_through_the_checkpoint(tmp_path):
    boxes = np.random.default_rng(0).uniform(0, 640, size=(50, 4)).astype(np.float32)
    xy = np.random.default_rng(1).uniform(-0.2, 0.8, size=(50, 2)).astype(np.float32)
    model = BoxToXY()
    model.fit_normalisation(boxes, xy)
    model.save(tmp_path / "mapping.pth")
    loaded = BoxToXY.load(tmp_path)
    for name in ("input_mean", "input_std", "output_mean", "output_std"):
        assert torch.equal(getattr(loaded, name), getattr(model, name))
    np.testing.assert_allclose(loaded.predict(boxes[0]), model.predict(boxes[0]))
    assert not torch.allclose(loaded.input_mean, torch.zeros(4))  # never the hard-coded defaults


def test_mlp_learns_a_synthetic_affine_map(tmp_path):
    synthetic_dataset(tmp_path / "data.npz")
    report = train_mapping(MappingTrainSettings(tmp_path / "data.npz", tmp_path / "run", max_epochs=400, patience=50,
                                                restarts=1))
    assert report["split"] == {"train": 240, "test": 240, "val": 120}
    assert report["mlp"]["median_m"] < 0.004 and report["mlp"]["p95_m"] < 0.01
    assert set(report["mlp"]["per_class"]) == {"duck", "ball"}
    assert (tmp_path / "run" / "error_histogram.png").is_file()
    with pytest.raises(FileExistsError):
        train_mapping(MappingTrainSettings(tmp_path / "data.npz", tmp_path / "run"))


def test_split_is_the_original_0_4_0_4_0_2():
    parts = split_indices(1000)
    assert [len(parts[k]) for k in ("train", "test", "val")] == [400, 400, 200]
    assert len(np.unique(np.concatenate(list(parts.values())))) == 1000


def test_bad_mapping_dataset_is_named(tmp_path):
    (tmp_path / "junk.npz").write_bytes(b"junk")
    with pytest.raises(ValueError, match="junk.npz"):
        load_dataset(tmp_path / "junk.npz")
    np.savez(tmp_path / "partial.npz", boxes_xyxy=np.zeros((3, 4)))
    with pytest.raises(ValueError, match="xy_m"):
        load_dataset(tmp_path / "partial.npz")
    (tmp_path / "empty.npz").write_bytes(b"")
    np.save(tmp_path / "bare.npy", np.zeros(3))
    for name in ("empty.npz", "bare.npy"):
        with pytest.raises(ValueError, match=f"{name} is not a mapping dataset"):
            load_dataset(tmp_path / name)
    boxes, classes = np.zeros((3, 4)), np.array(["duck"] * 3)
    for field, fields in (("xy_m", {"xy_m": np.zeros(3), "classes": classes}),
                          ("classes", {"xy_m": np.zeros((3, 2)), "classes": classes[:2]})):
        np.savez(tmp_path / "shapes.npz", boxes_xyxy=boxes, **fields)
        with pytest.raises(ValueError, match=rf"shapes.npz: {field} is \(\d+,\), expected"):
            load_dataset(tmp_path / "shapes.npz")


def test_a_file_that_is_no_mapping_model_is_named(tmp_path):
    torch.save({"model": {}, "config": {}}, tmp_path / "model.pth")  # a detector's, say
    (tmp_path / "junk.pth").write_bytes(b"junk")
    for name in ("model.pth", "junk.pth"):
        with pytest.raises(ValueError, match=f"{name} is not a mapping model"):
            MappingSet.load(tmp_path / name)


def test_one_mlp_per_class_learns_what_a_shared_one_cannot(tmp_path):
    synthetic_dataset(tmp_path / "data.npz", duck_offset_m=0.02)
    common = dict(max_epochs=300, patience=40, restarts=1)
    shared = train_mapping(MappingTrainSettings(tmp_path / "data.npz", tmp_path / "shared", per_class=False, **common))
    per_class = train_mapping(MappingTrainSettings(tmp_path / "data.npz", tmp_path / "per_class", **common))
    assert not shared["per_class_models"] and per_class["per_class_models"]
    assert set(per_class["fits"]) == {"duck", "ball"} and set(shared["fits"]) == {"*"}
    assert per_class["fits"]["duck"]["train"] + per_class["fits"]["ball"]["train"] == 240
    assert per_class["mlp"]["p95_m"] < 0.01 < shared["mlp"]["p95_m"]
    mapping = MappingSet.load(tmp_path / "per_class")
    assert mapping.per_class and set(mapping.models) == {"duck", "ball"}
    box = np.array([300, 200, 340, 240], dtype=np.float32)
    assert abs((mapping.predict(box, "duck") - mapping.predict(box, "ball"))[0] - 0.02) < 0.006
    with pytest.raises(KeyError, match="cup"):
        mapping.predict(box, "cup")


def test_a_class_too_rare_to_split_is_named_with_its_rows(tmp_path):
    boxes, xy = synthetic_dataset(tmp_path / "data.npz", n=60)
    classes = np.array(["duck"] * 58 + ["ball"] * 2)  # too few balls to fall in both the train and val split
    np.savez(tmp_path / "rare.npz", boxes_xyxy=boxes, xy_m=xy, classes=classes, scales=np.ones(60, np.float32))
    with pytest.raises(ValueError, match=r"rare\.npz: class 'ball' has 2 row\(s\), .*\(--shared\)"):
        train_mapping(MappingTrainSettings(tmp_path / "rare.npz", tmp_path / "run", restarts=1))
    assert not (tmp_path / "run").exists()


def test_restarts_keep_the_seed_with_the_lowest_validation_loss(tmp_path, monkeypatch):
    import kukapick.mapping.box_to_xy as box_to_xy

    fitted = []  # each restart's weights, in the order fitted: the classes' restarts one after the other

    def recording_fit(*args):
        fit = real_fit(*args)
        fitted.append({name: value.clone() for name, value in fit[0].state_dict().items()})
        return fit
    real_fit = box_to_xy.fit_mlp
    monkeypatch.setattr(box_to_xy, "fit_mlp", recording_fit)
    synthetic_dataset(tmp_path / "data.npz")
    report = train_mapping(MappingTrainSettings(tmp_path / "data.npz", tmp_path / "run", max_epochs=60, patience=20,
                                                restarts=3, seed=7))
    saved = MappingSet.load(tmp_path / "run")
    for first, (name, fit) in zip(range(0, len(fitted), 3), report["fits"].items()):
        losses = fit["val_loss_per_seed"]
        assert len(losses) == 3 and fit["best_val_loss"] == min(losses) and len(set(losses)) == 3
        assert fit["best_seed"] == 7 + losses.index(min(losses))
        saved_weights = saved.models[name].state_dict()
        best = fitted[first + losses.index(min(losses))]
        assert all(torch.equal(saved_weights[key], value) for key, value in best.items())
    with pytest.raises(ValueError, match="restarts"):
        train_mapping(MappingTrainSettings(tmp_path / "data.npz", tmp_path / "other", restarts=0))


def test_a_single_model_checkpoint_loads_as_a_shared_mapping(tmp_path):
    model = BoxToXY()
    rng = np.random.default_rng(0)
    model.fit_normalisation(rng.uniform(0, 640, (20, 4)).astype(np.float32), rng.uniform(0, 1, (20, 2)).astype(np.float32))
    model.save(tmp_path / "mapping.pth")
    mapping = MappingSet.load(tmp_path)
    assert not mapping.per_class
    box = np.array([1, 2, 30, 40], dtype=np.float32)
    np.testing.assert_allclose(mapping.predict(box, "duck"), model.predict(box))
    np.testing.assert_allclose(mapping.predict(box, "ball"), model.predict(box))
    with pytest.raises(FileNotFoundError):
        MappingSet.load(tmp_path / "nowhere")


def test_missed_detection_fallback_is_the_placement_region_centre():
    from types import SimpleNamespace

    from kukapick.envs.task import TaskConfig

    config = TaskConfig(placement_x_m=(0.5, 0.7), placement_y_m=(-0.1, 0.3))
    base = SimpleNamespace(task=SimpleNamespace(config=config), sim=SimpleNamespace(layout=SimpleNamespace(tray_floor_z_m=0.1)))
    env = SimpleNamespace(unwrapped=base)
    np.testing.assert_allclose(placement_centre(env, "ball"), [0.6, 0.1, 0.13])
    np.testing.assert_allclose(placement_centre(env, "duck"), [0.6, 0.1, 0.145])


class _ImageDetector:
    """Stands in for a trained detector: a duck box computed from the image, never a ball."""

    def predict(self, rgb, score_threshold):
        from kukapick.detection.model import Detections

        value = float(rgb.astype(np.float64).mean())
        return Detections(np.array([[value, value, value + 10, value + 10]], dtype=np.float32), ["duck"], np.ones(1))


def test_recording_in_worker_processes_equals_the_serial_run(tmp_path, monkeypatch):
    from kukapick.detection import model as detection_model
    from kukapick.mapping.box_to_xy import record_dataset

    monkeypatch.setattr(detection_model.Detector, "load", classmethod(lambda cls, path: _ImageDetector()))
    (tmp_path / "detector").mkdir()
    serial = record_dataset(tmp_path / "detector", 4, tmp_path / "serial.npz", seed=3, progress=False)
    parallel = record_dataset(tmp_path / "detector", 4, tmp_path / "parallel.npz", seed=3, progress=False, workers=2)
    assert serial["samples"] == parallel["samples"] == 4
    assert serial["missed_detections"] == parallel["missed_detections"] == {"duck": 0, "ball": 4}
    a, b = load_dataset(tmp_path / "serial.npz"), load_dataset(tmp_path / "parallel.npz")
    for field in ("boxes_xyxy", "xy_m", "z_m", "classes", "scales"):
        np.testing.assert_array_equal(a[field], b[field])
    assert set(a["classes"]) == {"duck"} and np.all((a["z_m"] > 0.005) & (a["z_m"] < 0.08))
    with pytest.raises(FileExistsError):
        record_dataset(tmp_path / "detector", 4, tmp_path / "serial.npz")
    with pytest.raises(ValueError, match="workers"):
        record_dataset(tmp_path / "detector", 4, tmp_path / "other.npz", workers=0)


def test_height_model_is_fitted_when_the_dataset_has_heights(tmp_path):
    boxes, xy = synthetic_dataset(tmp_path / "plain.npz")
    with np.load(tmp_path / "plain.npz") as data:
        fields = {k: data[k] for k in data.files}
    width = boxes[:, 2] - boxes[:, 0]
    fields["z_m"] = (0.001 * width + np.where(fields["classes"] == "duck", 0.0, 0.01)).astype(np.float32)
    np.savez(tmp_path / "with_z.npz", **fields)
    settings = dict(max_epochs=30, patience=10, restarts=1)
    report = train_mapping(MappingTrainSettings(tmp_path / "with_z.npz", tmp_path / "run", **settings))
    assert report["height_model"]["p95_m"] < 1e-4 < report["height_nominal"]["median_m"]
    mapping = MappingSet.load(tmp_path / "run")
    box = np.array([100, 100, 140, 140], dtype=np.float32)
    assert mapping.predict_height(box, "duck") == pytest.approx(0.04, abs=1e-5)
    assert mapping.predict_height(box, "ball") == pytest.approx(0.05, abs=1e-5)
    plain = train_mapping(MappingTrainSettings(tmp_path / "plain.npz", tmp_path / "plain", **settings))
    assert "height_model" not in plain and MappingSet.load(tmp_path / "plain").predict_height(box, "duck") is None


def test_mapping_cli_flags_reach_the_settings():
    from kukapick.cli import build_parser

    args = build_parser().parse_args(["mapping", "train", "--data", "d.npz", "--out", "runs/no_such_run", "--shared", "--restarts", "2"])
    assert args.shared and args.restarts == 2 and args.hidden == [6, 10]
    defaults = build_parser().parse_args(["mapping", "train", "--data", "d.npz", "--out", "runs/no_such_run"])
    assert not defaults.shared and defaults.restarts == MappingTrainSettings(None, None).restarts
    assert build_parser().parse_args(["mapping", "dataset", "--detector", "r", "--out", "o.npz", "--workers", "2"]).workers == 2


def test_a_detector_that_finds_nothing_is_a_named_error_and_writes_nothing(tmp_path, monkeypatch, capsys):
    import kukapick.mapping.box_to_xy as box_to_xy
    from kukapick.cli import main

    monkeypatch.setattr(box_to_xy, "_record_scenes", lambda *args: ([], {"duck": 1, "ball": 1}))
    (tmp_path / "det").mkdir()
    out = tmp_path / "map.npz"
    assert main(["mapping", "dataset", "--detector", str(tmp_path / "det"), "--samples", "4", "--out", str(out)]) == 2
    assert f"the detector found no object in 2 scenes; is {tmp_path / 'det'} trained?" in capsys.readouterr().err
    assert not out.exists()


def test_a_dataset_holding_pickled_objects_is_named_without_numpy_s_unsafe_hint(tmp_path):
    np.savez(tmp_path / "objects.npz", boxes_xyxy=np.array([{"a": 1}], dtype=object))
    with pytest.raises(ValueError, match=r"objects.npz is not a mapping dataset \(.npz\): it holds pickled objects,"
                                         " which kukapick never loads") as refused:
        load_dataset(tmp_path / "objects.npz")
    assert "allow_pickle" not in str(refused.value)


@pytest.mark.parametrize("content", [b"\x89PNG\r\n\x1a\n", b"x,y\n1,2\n"])
def test_a_file_that_is_no_npz_archive_is_named_as_such(tmp_path, content):
    (tmp_path / "boxes.npz").write_bytes(content)
    with pytest.raises(ValueError, match=r"boxes.npz is not a mapping dataset \(.npz\): not a zip archive"):
        load_dataset(tmp_path / "boxes.npz")


def test_a_dataset_with_a_value_that_is_not_finite_names_the_field_and_row(tmp_path):
    xy_m = np.zeros((3, 2), np.float32)
    xy_m[1, 0] = np.nan
    np.savez(tmp_path / "nan.npz", boxes_xyxy=np.ones((3, 4), np.float32), xy_m=xy_m, classes=np.array(["duck"] * 3))
    with pytest.raises(ValueError, match=r"nan.npz: xy_m is not finite in row 1 \(1 row\(s\) in all\)"):
        load_dataset(tmp_path / "nan.npz")


def test_mapping_train_writes_into_no_folder_holding_its_files_and_names_a_folder_given_as_data(tmp_path):
    from kukapick.mapping.box_to_xy import MappingTrainSettings, train_mapping

    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "report.json").write_text('{"mine": "precious"}')
    with pytest.raises(FileExistsError, match=r"run holds report.json, which a mapping run would overwrite"):
        train_mapping(MappingTrainSettings(tmp_path / "data.npz", tmp_path / "run"))
    assert (tmp_path / "run" / "report.json").read_text() == '{"mine": "precious"}'
    with pytest.raises(IsADirectoryError, match=r"run is a folder, not a mapping dataset"):
        load_dataset(tmp_path / "run")
