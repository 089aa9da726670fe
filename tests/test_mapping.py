import io

import numpy as np
import pytest
import torch

from kukapick.mapping.box_to_xy import BoxToXY, MappingTrainSettings, load_dataset, split_indices, train_mapping


def synthetic_dataset(path, n=600, seed=0):
    """Boxes whose centre maps affinely to table (x, y): what the MLP must learn."""
    rng = np.random.default_rng(seed)
    centre = rng.uniform([150, 120], [490, 360], size=(n, 2))
    half = rng.uniform(15, 30, size=(n, 1))
    boxes = np.hstack([centre - half, centre + half]).astype(np.float32)
    xy = (centre @ np.array([[0.0, -0.0011], [-0.0012, 0.0]]) + [0.9, 0.45]).astype(np.float32)
    classes = np.array(["duck", "ball"] * (n // 2))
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
    report = train_mapping(MappingTrainSettings(tmp_path / "data.npz", tmp_path / "run", max_epochs=400, patience=50))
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
