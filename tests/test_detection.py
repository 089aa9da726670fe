import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from kukapick.detection.dataset import boxes_from_segmentation, check_dataset, load_samples, split_counts
from kukapick.detection.evaluate import average_precision, count_matches, evaluate_detector
from kukapick.detection.labelimg import AnnotationError, BoxAnnotation, ImageAnnotation, read_xml, to_xml
from kukapick.detection.model import Detector, DetectorConfig, build_model, initial_model, save_model
from kukapick.detection.train import DetectorTrainSettings, train_detector

HAND_WRITTEN = """<annotation verified="yes">
\t<folder>photos</folder>
\t<filename>duck_photo.jpg</filename>
\t<path>/home/me/photos/duck_photo.jpg</path>
\t<source>
\t\t<database>Unknown</database>
\t</source>
\t<size>
\t\t<width>64</width>
\t\t<height>48</height>
\t\t<depth>3</depth>
\t</size>
\t<segmented>0</segmented>
\t<object>
\t\t<name>duck</name>
\t\t<pose>Unspecified</pose>
\t\t<truncated>1</truncated>
\t\t<difficult>1</difficult>
\t\t<bndbox>
\t\t\t<xmin>10.6</xmin>
\t\t\t<ymin>5.2</ymin>
\t\t\t<xmax>30.9</xmax>
\t\t\t<ymax>25</ymax>
\t\t</bndbox>
\t</object>
</annotation>
"""


def write_sample(folder: Path, name: str, boxes: list[BoxAnnotation], size=(64, 48), colour_boxes=True) -> None:
    """A synthetic image (grey, each box filled with its class colour) and its LabelImg XML."""
    width, height = size
    image = np.full((height, width, 3), 90, np.uint8)
    if colour_boxes:
        for box in boxes:
            image[box.ymin:box.ymax, box.xmin:box.xmax] = (0, 220, 255) if box.name == "duck" else (240, 240, 240)
    folder.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(folder / f"{name}.png"), image)
    annotation = ImageAnnotation(filename=f"{name}.png", width=width, height=height, objects=tuple(boxes))
    (folder / f"{name}.xml").write_text(to_xml(annotation))


def tiny_dataset(root: Path, n: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    for i in range(n):
        x, y = int(rng.integers(2, 20)), int(rng.integers(2, 14))
        boxes = [BoxAnnotation("duck", x, y, x + 16, y + 16), BoxAnnotation("ball", x + 24, y + 18, x + 38, y + 32)]
        write_sample(root, f"{i:03d}", boxes)


@pytest.mark.parametrize(("images", "fractions", "counts"), [
    (3, (0, 0.5, 0.5), [0, 2, 1]),  # each share rounded alone gave 2 + 2 of 3 images
    (1, (0, 0.5, 0.5), [0, 1, 0]),  # and the train split, asked for none, an image
    (1000, (0.8, 0.1, 0.1), [800, 100, 100]),
    (10, (0.7, 0.2, 0.1), [7, 2, 1]),
])
def test_a_split_s_image_counts_add_up_to_the_images_rendered(images, fractions, counts):
    assert split_counts(images, fractions) == counts


def test_generated_xml_round_trips(tmp_path):
    annotation = ImageAnnotation(filename="a.png", width=640, height=480, folder="/data", path="/data/a.png",
                                 objects=(BoxAnnotation("duck", 1, 2, 30, 40), BoxAnnotation("ball", 5, 6, 7, 8)))
    text = to_xml(annotation)
    assert not text.startswith("<?xml") and "\n\t<folder>/data</folder>" in text
    (tmp_path / "a.xml").write_text(text)
    assert read_xml(tmp_path / "a.xml") == annotation


def test_hand_written_labelimg_file_is_read(tmp_path):
    (tmp_path / "duck_photo.xml").write_text(HAND_WRITTEN)
    annotation = read_xml(tmp_path / "duck_photo.xml")
    assert annotation.verified and annotation.filename == "duck_photo.jpg"
    assert annotation.objects == (BoxAnnotation("duck", 10, 5, 30, 25, difficult=True, truncated=True),)


def test_xml_in_a_separate_folder_and_jpg_images(tmp_path):
    (tmp_path / "xml").mkdir()
    (tmp_path / "xml" / "duck_photo.xml").write_text(HAND_WRITTEN)
    (tmp_path / "images").mkdir()
    cv2.imwrite(str(tmp_path / "images" / "duck_photo.jpg"), np.zeros((48, 64, 3), np.uint8))
    samples, problems = load_samples(tmp_path / "images", ["duck"], annotations_dir=tmp_path / "xml")
    assert problems == [] and samples[0].image_path.name == "duck_photo.jpg"


@pytest.mark.parametrize(
    "break_it, message",
    [
        (lambda d: (d / "000.xml").write_text("<annotation><size>"), "malformed XML"),
        (lambda d: (d / "000.png").unlink(), "is missing"),
        (lambda d: (d / "000.png").write_bytes(b"not an image"), "cannot be read"),
        (lambda d: write_sample(d, "000", [BoxAnnotation("duck", 50, 10, 70, 20)]), "outside"),
        (lambda d: write_sample(d, "000", [BoxAnnotation("duck", 10, 10, 10, 20)]), "zero area"),
        (lambda d: write_sample(d, "000", [BoxAnnotation("duck", 20, 2, 2, 20)]), "corners swapped"),
        (lambda d: (d / "000.xml").write_text('<?xml version="1.0" encoding="GB2312"?>' + (d / "000.xml").read_text()),
         "cannot decode its declared encoding"),
        (lambda d: (d / "000.xml").write_text('<?xml version="1.0" encoding="foo"?>' + (d / "000.xml").read_text()),
         "cannot decode its declared encoding"),
        (lambda d: write_sample(d, "000", [BoxAnnotation("cat", 1, 1, 9, 9)]), "unknown class"),
        (lambda d: (d / "000.xml").write_text((d / "000.xml").read_text().replace("<width>64", "<width>65")),
         "<size> says 65x48"),
    ],
    ids=["malformed", "missing-image", "unreadable-image", "outside", "zero-area", "swapped-corners",
         "multi-byte-encoding", "unknown-encoding", "unknown-class", "size"],
)
def test_each_kind_of_bad_data_names_the_file(tmp_path, break_it, message):
    tiny_dataset(tmp_path, 3, seed=0)
    break_it(tmp_path)
    with pytest.raises(AnnotationError, match=message) as error:
        load_samples(tmp_path, ["duck", "ball"])
    assert "000.xml" in str(error.value)
    usable, skipped = load_samples(tmp_path, ["duck", "ball"], skip_bad=True)
    assert len(usable) == 2 and len(skipped) == 1 and "000.xml" in skipped[0]


def test_an_image_two_xml_files_claim_keeps_the_one_named_after_it(tmp_path):
    from kukapick.detection.dataset import find_samples

    write_sample(tmp_path, "0001", [BoxAnnotation("duck", 2, 2, 20, 20)])
    write_sample(tmp_path, "b_0001", [BoxAnnotation("ball", 30, 10, 50, 30)])  # renamed, its <filename> stale:
    (tmp_path / "b_0001.xml").write_text((tmp_path / "b_0001.xml").read_text().replace("b_0001.png", "0001.png"))
    samples, bad, unannotated = find_samples(tmp_path)
    assert [(s.xml_path.name, s.image_path.name) for s in samples] == [("0001.xml", "0001.png")]
    assert len(bad) == 1 and re.search(r"b_0001\.xml: <filename> '0001\.png' is 0001\.png, which 0001\.xml "
                                       r"annotate\(s\) too: fix <filename>", bad[0][1])
    assert unannotated == []  # b_0001.png has an XML, a broken one
    (tmp_path / "0001.xml").rename(tmp_path / "a_copy.xml")  # now neither XML is named after 0001.png
    samples, bad, unannotated = find_samples(tmp_path)
    assert samples == [] and [Path(xml).name for xml, _ in bad] == ["a_copy.xml", "b_0001.xml"]
    assert unannotated == []  # claimed twice, not left without an XML


def test_class_names_differing_only_in_case_are_warned_of(tmp_path, capsys):
    from kukapick.cli import main

    tiny_dataset(tmp_path, 2, seed=1)
    (tmp_path / "001.xml").write_text((tmp_path / "001.xml").read_text().replace("<name>duck<", "<name>Duck<"))
    assert check_dataset(tmp_path)["classes_differing_in_case"] == [["Duck", "duck"]]
    assert main(["detector", "check", "--data", str(tmp_path)]) == 0
    assert "WARNING: classes 'Duck', 'duck' differ only in case" in capsys.readouterr().out


def test_check_reports_counts_and_bad_files(tmp_path, capsys):
    from kukapick.cli import main

    tiny_dataset(tmp_path, 4, seed=1)
    write_sample(tmp_path, "bad", [BoxAnnotation("duck", 10, 10, 10, 20)])
    report = check_dataset(tmp_path, ["duck", "ball"])
    assert report["images"] == 4 and report["objects_per_class"] == {"ball": 4, "duck": 4}
    assert len(report["bad_files"]) == 1 and "bad.xml" in report["bad_files"][0]["file"]
    assert main(["detector", "check", "--data", str(tmp_path), "--json", str(tmp_path / "r.json")]) == 1
    assert set(json.loads((tmp_path / "r.json").read_text())) >= {"images", "objects_per_class", "bad_files"}


def test_boxes_come_from_the_segmentation_mask():
    mask = np.full((10, 12), -1, np.int32)
    mask[2:5, 3:8] = 7
    mask[9, 0] = 8  # one pixel: below the visibility threshold
    assert boxes_from_segmentation(mask, {"duck": 7, "ball": 8}, min_pixels=2) == [BoxAnnotation("duck", 3, 2, 8, 5)]


def test_map_of_hand_made_predictions_matches_hand_computation():
    targets = [{"boxes": torch.tensor([[0.0, 0, 10, 10], [20, 20, 30, 30]]), "labels": torch.tensor([1, 1]),
                "iscrowd": torch.tensor([0, 0])}]
    predictions = [{"boxes": torch.tensor([[0.0, 0, 10, 10], [50, 50, 60, 60]]), "scores": torch.tensor([0.9, 0.8]),
                    "labels": torch.tensor([1, 1])}]
    report = average_precision(predictions, targets, ["duck"])
    # One hit ranked first, one miss: precision 1 up to recall 0.5, then nothing. COCO's 101-point
    # interpolation counts the recall points 0, 0.01, ..., 0.50: AP = 51 / 101 at every IoU threshold.
    assert report["ap"]["0.5"] == pytest.approx(51 / 101)
    assert report["per_class"]["duck"]["ap_0.8"] == pytest.approx(51 / 101)
    assert report["map"] == pytest.approx(51 / 101)
    counts = count_matches(predictions, targets, ["duck"], score_threshold=0.5, iou_threshold=0.8)
    assert counts == {"duck": {"tp": 1, "fn": 1, "fp": 1}}


def test_a_few_iterations_lower_the_loss_and_the_model_saves_loads_predicts(tmp_path):
    tiny_dataset(tmp_path / "data" / "train", 8, seed=2)
    tiny_dataset(tmp_path / "data" / "val", 2, seed=3)
    summary = train_detector(DetectorTrainSettings(
        data_dir=tmp_path / "data", out_dir=tmp_path / "run", classes=["duck", "ball"], backbone="tiny",
        epochs=4, batch_size=4, learning_rate=0.01, min_size=64, max_size=64, progress=False))
    losses = [epoch["train_loss"] for epoch in summary["history"]]
    assert losses[-1] < losses[0]
    detector = Detector.load(tmp_path / "run")
    assert detector.config.classes == ["duck", "ball"]
    rgb = cv2.cvtColor(cv2.imread(str(tmp_path / "data/val/000.png")), cv2.COLOR_BGR2RGB)
    detections = detector.predict(rgb, score_threshold=0.0)
    # The same file's weights in a bare torchvision model, fed the image as torchvision wants it (CHW, 0-1)
    reference = build_model(detector.config).eval()
    reference.load_state_dict(torch.load(tmp_path / "run" / "model.pth", weights_only=True), strict=False)
    with torch.no_grad():
        expected = reference([torch.from_numpy(rgb).permute(2, 0, 1).float() / 255])[0]
    assert len(detections.boxes_xyxy) > 0
    np.testing.assert_allclose(detections.boxes_xyxy, expected["boxes"].numpy(), atol=1e-4)
    assert detections.labels == [["duck", "ball"][int(i) - 1] for i in expected["labels"]]
    with pytest.raises(FileExistsError, match="--resume"):
        train_detector(DetectorTrainSettings(data_dir=tmp_path / "data", out_dir=tmp_path / "run", epochs=1))
    resumed = train_detector(DetectorTrainSettings(
        data_dir=tmp_path / "data", out_dir=tmp_path / "run", classes=["duck", "ball"], backbone="tiny",
        epochs=5, batch_size=4, min_size=64, max_size=64, resume=True, progress=False))
    assert [e["epoch"] for e in resumed["history"]] == [1, 2, 3, 4, 5]
    last = tmp_path / "run" / "last.pth"
    last.write_bytes(last.read_bytes()[:1000])  # cut short
    with pytest.raises(ValueError, match=r"last.pth is not a detector training checkpoint \("):
        train_detector(DetectorTrainSettings(data_dir=tmp_path / "data", out_dir=tmp_path / "run", epochs=6,
                                             resume=True, progress=False))

    from kukapick.cli import main

    report = tmp_path / "eval.json"
    assert main(["detector", "eval", "--model", str(tmp_path / "run"), "--data", str(tmp_path / "data/val"),
                 "--json", str(report), "--pr-png", str(tmp_path / "pr.png")]) == 0
    data = json.loads(report.read_text())
    assert {"map", "map_50", "ap", "per_class", "counts_score_0.95_iou_0.8", "mean_inference_ms"} <= set(data)
    assert set(data["ap"]) == {"0.5", "0.8", "0.85", "0.9"} and (tmp_path / "pr.png").is_file()
    assert main(["detector", "predict", str(tmp_path / "data/val/000.png"), "--model", str(tmp_path / "run"),
                 "--out", str(tmp_path / "drawn"), "--score", "0"]) == 0
    assert cv2.imread(str(tmp_path / "drawn" / "000.png")).shape == (48, 64, 3)


def test_weights_loader_finds_a_file_in_the_torch_hub_cache(tmp_path, monkeypatch):
    import torchvision

    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    config = DetectorConfig(classes=["duck", "ball"], backbone="mobilenet_v3")
    with pytest.raises(FileNotFoundError, match="mobilenet_v3_large-8738ca79.pth"):
        initial_model(config, "imagenet")
    classifier = torchvision.models.mobilenet_v3_large(weights=None)
    (tmp_path / "hub" / "checkpoints").mkdir(parents=True)
    torch.save(classifier.state_dict(), tmp_path / "hub" / "checkpoints" / "mobilenet_v3_large-8738ca79.pth")
    model = initial_model(DetectorConfig(classes=["duck", "ball"], backbone="mobilenet_v3"), "imagenet")
    first_conv = model.backbone.body["0"][0].weight
    assert torch.equal(first_conv, classifier.features[0][0].weight)


def test_bare_checkpoint_needs_classes_and_class_count_must_match(tmp_path):
    config = DetectorConfig(classes=["duck", "ball"], backbone="mobilenet_v3")
    save_model(build_model(config), config, tmp_path / "model.pth")
    (tmp_path / "model.json").unlink()
    with pytest.raises(ValueError, match="pass the classes"):
        Detector.load(tmp_path / "model.pth")
    with pytest.raises(ValueError, match="predicts 2 classes"):
        Detector.load(tmp_path / "model.pth", classes=["duck", "ball", "cat"])


def test_every_backbone_builds_and_the_tiny_one_has_no_pretrained_weights():
    for backbone in ("resnet50", "mobilenet_v3", "tiny"):
        model = build_model(DetectorConfig(classes=["duck", "ball"], backbone=backbone))
        assert model.roi_heads.box_predictor.cls_score.out_features == 3
    with pytest.raises(ValueError, match="no coco weights for the tiny backbone"):
        initial_model(DetectorConfig(classes=["duck"], backbone="tiny"), "coco")


@pytest.mark.parametrize("field, value, error",
                         [("depth", "RGB", "<depth> is 'RGB'"), ("xmin", "inf", "<xmin> is 'inf'")])
def test_a_non_numeric_depth_or_infinite_coordinate_names_the_file_and_field(tmp_path, field, value, error):
    tiny_dataset(tmp_path, 2, seed=0)
    xml = tmp_path / "000.xml"
    xml.write_text(re.sub(f"<{field}>[^<]*</{field}>", f"<{field}>{value}</{field}>", xml.read_text(), count=1))
    with pytest.raises(AnnotationError, match=error) as raised:
        read_xml(xml)
    assert "000.xml" in str(raised.value)
    report = check_dataset(tmp_path)  # `detector check` lists the file instead of stopping
    assert report["images"] == 1 and "000.xml" in report["bad_files"][0]["file"]
    assert error in report["bad_files"][0]["reason"]


def test_a_missing_or_empty_depth_means_rgb(tmp_path):
    (tmp_path / "a.xml").write_text(HAND_WRITTEN.replace("<depth>3</depth>", "<depth></depth>"))
    assert read_xml(tmp_path / "a.xml").depth == 3
    (tmp_path / "a.xml").write_text(HAND_WRITTEN.replace("<depth>3</depth>", ""))
    assert read_xml(tmp_path / "a.xml").depth == 3


def test_a_validation_class_missing_from_training_names_the_file_before_training(tmp_path):
    tiny_dataset(tmp_path / "data" / "train", 2, seed=0)
    tiny_dataset(tmp_path / "data" / "val", 2, seed=1)
    write_sample(tmp_path / "data" / "val", "odd", [BoxAnnotation("cube", 2, 2, 12, 12)])
    with pytest.raises(AnnotationError, match=r"odd\.xml: object 1 \(cube\): unknown class"):
        train_detector(DetectorTrainSettings(data_dir=tmp_path / "data", out_dir=tmp_path / "run", backbone="tiny",
                                             epochs=1, min_size=64, max_size=64, progress=False))
    assert not (tmp_path / "run").exists()  # refused before any training
    from kukapick.detection.dataset import find_samples
    from kukapick.detection.evaluate import targets_of

    odd = [s for s in find_samples(tmp_path / "data" / "val")[0] if s.xml_path.name == "odd.xml"][0]
    with pytest.raises(AnnotationError, match=r"odd\.xml: object 1 \(cube\)"):
        targets_of(odd, ["ball", "duck"])


def test_a_validation_set_without_objects_is_refused_naming_the_folder(tmp_path):
    tiny_dataset(tmp_path / "data" / "train", 2, seed=0)
    write_sample(tmp_path / "data" / "val", "empty", [])
    with pytest.raises(ValueError, match=r"no validation objects to score in .*val"):
        train_detector(DetectorTrainSettings(data_dir=tmp_path / "data", out_dir=tmp_path / "run", backbone="tiny",
                                             epochs=1, min_size=64, max_size=64, progress=False))


def test_a_run_always_leaves_a_model_even_unscored_and_in_a_new_nested_folder(tmp_path, monkeypatch):
    import kukapick.detection.train as train_module

    tiny_dataset(tmp_path / "data" / "train", 2, seed=0)
    tiny_dataset(tmp_path / "data" / "val", 1, seed=1)
    # mAP -1 is what torchmetrics reports when nothing can be scored: no epoch beats the starting -1.
    monkeypatch.setattr(train_module, "compute_map", lambda *args: {"map": -1.0, "ap": {"0.8": -1.0}})
    out = tmp_path / "runs" / "new" / "run"
    train_detector(DetectorTrainSettings(data_dir=tmp_path / "data", out_dir=out, backbone="tiny", epochs=1,
                                         batch_size=2, min_size=64, max_size=64, progress=False))
    assert (out / "model.pth").is_file() and (out / "last.pth").is_file()


def test_a_pretrained_run_resumes_with_its_frozen_norm_and_refuses_other_model_settings(tmp_path, monkeypatch):
    import torchvision

    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    (tmp_path / "torch" / "hub" / "checkpoints").mkdir(parents=True)
    torch.save(torchvision.models.mobilenet_v3_large(weights=None).state_dict(),
               tmp_path / "torch" / "hub" / "checkpoints" / "mobilenet_v3_large-8738ca79.pth")
    tiny_dataset(tmp_path / "data" / "train", 2, seed=0)
    tiny_dataset(tmp_path / "data" / "val", 1, seed=1)
    options = {"data_dir": tmp_path / "data", "out_dir": tmp_path / "run", "backbone": "mobilenet_v3",
               "weights": "imagenet", "batch_size": 2, "min_size": 64, "max_size": 64, "progress": False}
    train_detector(DetectorTrainSettings(epochs=1, **options))
    with pytest.raises(ValueError, match=r"other model settings \(min_size: 64 -> 96; weights: 'imagenet' -> 'none'\);"
                                         r" resume with the run's own \(--min-size 64 --weights imagenet, or the --preset"):
        train_detector(DetectorTrainSettings(epochs=2, resume=True, **{**options, "min_size": 96, "weights": "none"}))
    (tmp_path / "torch" / "hub" / "checkpoints" / "mobilenet_v3_large-8738ca79.pth").unlink()  # resuming needs none
    resumed = train_detector(DetectorTrainSettings(epochs=2, resume=True, **options))
    assert [e["epoch"] for e in resumed["history"]] == [1, 2]
    assert Detector.load(tmp_path / "run").config.norm == "frozen"


def test_a_last_pth_without_a_saved_config_still_resumes_from_the_options(tmp_path, capsys):
    tiny_dataset(tmp_path / "data" / "train", 2, seed=0)
    tiny_dataset(tmp_path / "data" / "val", 1, seed=1)
    options = {"data_dir": tmp_path / "data", "out_dir": tmp_path / "run", "backbone": "tiny", "batch_size": 2,
               "min_size": 64, "max_size": 64, "progress": False}
    train_detector(DetectorTrainSettings(epochs=1, **options))
    state = torch.load(tmp_path / "run" / "last.pth", weights_only=True)
    del state["config"], state["weights"]  # as written before the config was saved
    torch.save(state, tmp_path / "run" / "last.pth")
    capsys.readouterr()
    resumed = train_detector(DetectorTrainSettings(epochs=2, resume=True, **options))
    trained = capsys.readouterr().out
    assert "epoch 2:" in trained and "epoch 1:" not in trained  # resumed, not started over
    assert [e["epoch"] for e in resumed["history"]] == [1, 2]
    assert "config" in torch.load(tmp_path / "run" / "last.pth", weights_only=True)


def test_predict_never_overwrites_an_input_an_existing_file_or_another_prediction(tmp_path):
    from kukapick.detection.predict import predict_files

    config = DetectorConfig(classes=["duck", "ball"], backbone="tiny", min_size=64, max_size=64)
    save_model(build_model(config), config, tmp_path / "run" / "model.pth")
    tiny_dataset(tmp_path / "a", 1, seed=0)
    tiny_dataset(tmp_path / "b", 1, seed=1)
    original = (tmp_path / "a" / "000.png").read_bytes()
    with pytest.raises(FileExistsError, match=r"overwrite the input image .*a/000\.png"):
        list(predict_files(tmp_path / "run", [tmp_path / "a" / "000.png"], tmp_path / "a"))
    assert (tmp_path / "a" / "000.png").read_bytes() == original
    with pytest.raises(ValueError, match=r"a/000\.png and .*b/000\.png would both be drawn to"):
        list(predict_files(tmp_path / "run", [tmp_path / "a" / "000.png", tmp_path / "b" / "000.png"],
                           tmp_path / "out"))
    assert not (tmp_path / "out").exists()
    assert len(list(predict_files(tmp_path / "run", [tmp_path / "a" / "000.png"], tmp_path / "out", 0.0))) == 1
    drawn = (tmp_path / "out" / "000.png").read_bytes()
    with pytest.raises(FileExistsError, match=r"out/000\.png already exists"):
        list(predict_files(tmp_path / "run", [tmp_path / "b" / "000.png"], tmp_path / "out"))
    assert (tmp_path / "out" / "000.png").read_bytes() == drawn
    with pytest.raises(FileNotFoundError, match=r"image .*nonexistent\.png not found"):
        list(predict_files(tmp_path / "run", [tmp_path / "nonexistent.png"], tmp_path / "out2"))


def test_a_jpeg_with_an_exif_rotation_is_read_as_stored_like_labelimg(tmp_path):
    from PIL import Image

    from kukapick.detection.dataset import read_rgb

    tiny_dataset(tmp_path, 1, seed=0)
    pixels = cv2.cvtColor(cv2.imread(str(tmp_path / "000.png")), cv2.COLOR_BGR2RGB)
    exif = Image.Exif()
    exif[0x0112] = 6  # "rotate 90 CW to display", as a phone in portrait writes it
    Image.fromarray(pixels).save(tmp_path / "000.jpg", exif=exif, quality=95)
    (tmp_path / "000.png").unlink()
    xml = tmp_path / "000.xml"
    xml.write_text(xml.read_text().replace("000.png", "000.jpg"))
    assert len(load_samples(tmp_path, ["duck", "ball"])[0]) == 1  # the boxes fit the stored 64 x 48
    assert read_rgb(tmp_path / "000.jpg").shape == (48, 64, 3)


def test_validation_xml_in_a_folder_of_its_own_is_read_for_the_validation_images(tmp_path):
    from kukapick.cli import main

    tiny_dataset(tmp_path / "data" / "train", 2, seed=0)
    tiny_dataset(tmp_path / "data" / "val", 1, seed=1)
    for split in ("train", "val"):  # the same file names in both splits, each split's XML elsewhere
        (tmp_path / "xml" / split).mkdir(parents=True)
        for xml in (tmp_path / "data" / split).glob("*.xml"):
            xml.rename(tmp_path / "xml" / split / xml.name)
    common = ["detector", "train", "--data", str(tmp_path / "data"), "--backbone", "tiny", "--epochs", "1",
              "--min-size", "64", "--max-size", "64", "--annotations", str(tmp_path / "xml" / "train")]
    assert main([*common, "--out", str(tmp_path / "run")]) == 2  # val has no XML beside its images
    assert main([*common, "--out", str(tmp_path / "run"), "--val-annotations", str(tmp_path / "xml" / "val")]) == 0
    assert json.loads((tmp_path / "run" / "train_summary.json").read_text())["val_images"] == 1


def trained_whole_run(tmp_path: Path, train_images: int, epochs: int) -> dict:
    """A tiny train/val dataset in ``tmp_path/data`` and the options of a tiny detector run on it, trained
    uninterrupted into ``tmp_path/whole``: what an interrupted and resumed run must reproduce."""
    tiny_dataset(tmp_path / "data" / "train", train_images, seed=0)
    tiny_dataset(tmp_path / "data" / "val", 1, seed=1)
    options = {"data_dir": tmp_path / "data", "backbone": "tiny", "epochs": epochs, "batch_size": 2, "min_size": 64,
               "max_size": 64, "progress": False}
    train_detector(DetectorTrainSettings(out_dir=tmp_path / "whole", **options))
    return options


def test_a_resumed_run_trains_as_the_uninterrupted_one_and_keeps_its_learning_rate_unless_given(tmp_path, monkeypatch, capsys):
    import kukapick.detection.train as train_module

    options = trained_whole_run(tmp_path, train_images=6, epochs=2)
    scored = train_module.compute_map
    epochs_scored = []

    def interrupted_after_one_epoch(*args):
        epochs_scored.append(1)
        if len(epochs_scored) == 2:
            raise KeyboardInterrupt
        return scored(*args)

    monkeypatch.setattr(train_module, "compute_map", interrupted_after_one_epoch)
    capsys.readouterr()
    with pytest.raises(KeyboardInterrupt):
        train_detector(DetectorTrainSettings(out_dir=tmp_path / "parts", **options))
    assert (f"interrupted in epoch 2: {tmp_path / 'parts' / 'last.pth'} holds the run after epoch 1; --resume goes on"
            " from epoch 2") in capsys.readouterr().out
    monkeypatch.setattr(train_module, "compute_map", scored)
    train_detector(DetectorTrainSettings(out_dir=tmp_path / "parts", resume=True, **options))
    trained = capsys.readouterr().out
    assert "epoch 2:" in trained and "epoch 1:" not in trained  # the same weights by resuming, not by starting over
    whole, parts = (torch.load(tmp_path / run / "last.pth", weights_only=True)["model"] for run in ("whole", "parts"))
    assert all(torch.equal(whole[key], parts[key]) for key in whole)
    train_detector(DetectorTrainSettings(out_dir=tmp_path / "parts", resume=True,
                                         **{**options, "epochs": 3, "learning_rate": 0.002}))
    assert "epochs 2 -> 3" in capsys.readouterr().out
    state = torch.load(tmp_path / "parts" / "last.pth", weights_only=True)
    assert state["optimiser"]["param_groups"][0]["initial_lr"] == 0.002 and state["schedule"]["base_lrs"] == [0.002]
    train_detector(DetectorTrainSettings(out_dir=tmp_path / "parts", resume=True, **{**options, "epochs": 4}))
    assert torch.load(tmp_path / "parts" / "last.pth", weights_only=True)["schedule"]["base_lrs"] == [0.002]
    unsized = {key: value for key, value in options.items() if key not in ("epochs", "batch_size")}
    summary = train_detector(DetectorTrainSettings(out_dir=tmp_path / "parts", resume=True, **unsized))
    assert (summary["settings"]["epochs"], summary["settings"]["batch_size"]) == (4, 2)  # the run's own, not 10 and 2
    assert "epoch 5" not in capsys.readouterr().out


def test_a_run_stopped_in_its_first_epoch_after_saving_its_model_resumes(tmp_path, monkeypatch, capsys):
    import kukapick.detection.train as train_module

    options = trained_whole_run(tmp_path, train_images=4, epochs=1)
    saved = train_module.save_model

    def stopped_after_the_model(*args):  # a kill before the epoch's last.pth
        saved(*args)
        raise KeyboardInterrupt
    monkeypatch.setattr(train_module, "save_model", stopped_after_the_model)
    with pytest.raises(KeyboardInterrupt):
        train_detector(DetectorTrainSettings(out_dir=tmp_path / "parts", **options))
    monkeypatch.setattr(train_module, "save_model", saved)
    assert (tmp_path / "parts" / "model.pth").is_file()
    train_detector(DetectorTrainSettings(out_dir=tmp_path / "parts", resume=True, **options))
    whole, parts = (torch.load(tmp_path / run / "model.pth", weights_only=True) for run in ("whole", "parts"))
    assert all(torch.equal(whole[key], parts[key]) for key in whole)


def test_a_checkpoint_from_before_it_recorded_its_epochs_resumes_with_its_presets(tmp_path, capsys):
    tiny_dataset(tmp_path / "data" / "train", 2, seed=0)
    tiny_dataset(tmp_path / "data" / "val", 1, seed=1)
    options = {"data_dir": tmp_path / "data", "out_dir": tmp_path / "run", "backbone": "tiny", "min_size": 64,
               "max_size": 64, "progress": False, "preset": "quick"}
    train_detector(DetectorTrainSettings(epochs=6, batch_size=4, **options))  # the quick preset's 6 and 4
    state = torch.load(tmp_path / "run" / "last.pth", weights_only=True)
    del state["settings"]
    torch.save(state, tmp_path / "run" / "last.pth")
    capsys.readouterr()
    summary = train_detector(DetectorTrainSettings(resume=True, **options))
    assert (summary["settings"]["epochs"], summary["settings"]["batch_size"]) == (6, 4)  # not 10 and 2
    assert "epoch 7" not in capsys.readouterr().out


def test_resuming_from_a_file_that_is_no_training_checkpoint_names_it(tmp_path):
    tiny_dataset(tmp_path / "data" / "train", 2, seed=0)
    tiny_dataset(tmp_path / "data" / "val", 1, seed=1)
    (tmp_path / "run").mkdir()
    torch.save({"backbone.weight": torch.zeros(1)}, tmp_path / "run" / "last.pth")  # a model.pth, copied
    with pytest.raises(ValueError, match=r"run/last.pth is not a detector training checkpoint \(it lacks \['best_map'"):
        train_detector(DetectorTrainSettings(data_dir=tmp_path / "data", out_dir=tmp_path / "run", resume=True,
                                             backbone="tiny", progress=False))


@pytest.mark.parametrize(("resume", "sizes"), [(False, (6, 4, 0.02)), (True, (None, None, None))])
def test_the_cli_resumes_a_detector_with_its_own_epochs_not_the_presets(tmp_path, monkeypatch, resume, sizes):
    import kukapick.detection.train as train_module
    from kukapick.cli import main

    given = []
    monkeypatch.setattr(train_module, "train_detector", lambda settings: given.append(settings) or {"best_val_map": 0})
    assert main(["detector", "train", "--data", str(tmp_path), "--out", str(tmp_path / "run"), "--preset", "quick",
                 *(["--resume"] if resume else [])]) == 0
    assert (given[0].epochs, given[0].batch_size, given[0].learning_rate) == sizes  # None: the run's own


def test_fine_tuning_from_our_own_batch_norm_run_keeps_its_batch_norm(tmp_path):
    config = DetectorConfig(classes=["duck", "ball"], backbone="mobilenet_v3")
    save_model(build_model(config), config, tmp_path / "run" / "model.pth")  # no BatchNorm step counters saved
    fine_tuned = DetectorConfig(classes=["duck", "ball"], backbone="mobilenet_v3")
    model = initial_model(fine_tuned, str(tmp_path / "run" / "model.pth"))
    assert fine_tuned.norm == "batch" and isinstance(model.backbone.body["0"][1], torch.nn.BatchNorm2d)


def test_mobilenet_coco_weights_keep_torchvision_s_norm_epsilon(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    (tmp_path / "hub" / "checkpoints").mkdir(parents=True)
    coco = DetectorConfig(classes=["duck"], backbone="mobilenet_v3", norm="frozen")
    torch.save(build_model(coco, num_classes=91).state_dict(),
               tmp_path / "hub" / "checkpoints" / "fasterrcnn_mobilenet_v3_large_fpn-fb6a3cc7.pth")
    config = DetectorConfig(classes=["duck", "ball"], backbone="mobilenet_v3")
    model = initial_model(config, "coco")
    assert config.frozen_norm_eps == 1e-5 and model.backbone.body["0"][1].eps == 1e-5


def test_difficult_objects_are_neither_hits_nor_misses_in_the_counts():
    targets = [{"boxes": torch.tensor([[0.0, 0, 10, 10], [20, 20, 30, 30]]), "labels": torch.tensor([1, 1]),
                "iscrowd": torch.tensor([0, 1])}]
    found_both = [{"boxes": torch.tensor([[0.0, 0, 10, 10], [20, 20, 30, 30]]), "scores": torch.tensor([0.9, 0.8]),
                   "labels": torch.tensor([1, 1])}]
    assert count_matches(found_both, targets, ["duck"], 0.5, 0.8) == {"duck": {"tp": 1, "fn": 0, "fp": 0}}
    found_none = [{"boxes": torch.zeros((0, 4)), "scores": torch.zeros(0), "labels": torch.zeros(0, dtype=torch.int64)}]
    assert count_matches(found_none, targets, ["duck"], 0.5, 0.8) == {"duck": {"tp": 0, "fn": 1, "fp": 0}}


@pytest.mark.parametrize("text, difficult", [("0", False), ("1", True), ("false", False), ("True", True)])
def test_difficult_flags_are_read_as_labelimg_and_other_tools_write_them(tmp_path, text, difficult):
    (tmp_path / "a.xml").write_text(HAND_WRITTEN.replace("<difficult>1</difficult>", f"<difficult>{text}</difficult>"))
    assert read_xml(tmp_path / "a.xml").objects[0].difficult is difficult


def test_an_unreadable_flag_names_the_file_and_field(tmp_path):
    (tmp_path / "a.xml").write_text(HAND_WRITTEN.replace("<truncated>1</truncated>", "<truncated>yes</truncated>"))
    with pytest.raises(AnnotationError, match=r"a\.xml: object 1 \(duck\): <truncated> is 'yes', expected 0 or 1"):
        read_xml(tmp_path / "a.xml")


def test_eval_on_a_folder_with_no_usable_image_names_it(tmp_path, capsys):
    from kukapick.cli import main

    config = DetectorConfig(classes=["duck", "ball"], backbone="tiny", min_size=64, max_size=64)
    save_model(build_model(config), config, tmp_path / "run" / "model.pth")
    write_sample(tmp_path / "data", "bad", [BoxAnnotation("duck", 10, 10, 10, 20)])
    assert main(["detector", "eval", "--model", str(tmp_path / "run"), "--data", str(tmp_path / "data"),
                 "--skip-bad"]) == 2
    assert "no usable images in" in capsys.readouterr().err


def test_evaluating_no_sample_from_python_is_a_named_error():
    config = DetectorConfig(classes=["duck", "ball"], backbone="tiny", min_size=64, max_size=64)
    with pytest.raises(ValueError, match="evaluate_detector: no samples to evaluate"):
        evaluate_detector(Detector(build_model(config), config), [])


def test_fine_tuning_from_our_own_run_takes_each_class_s_predictor_rows_by_name(tmp_path, capsys):
    source = DetectorConfig(classes=["duck", "ball"], backbone="tiny", min_size=64, max_size=64)
    save_model(build_model(source), source, tmp_path / "run" / "model.pth")
    state = torch.load(tmp_path / "run" / "model.pth", weights_only=True)
    score, boxes = (state[f"roi_heads.box_predictor.{k}"] for k in ("cls_score.weight", "bbox_pred.weight"))
    # The classes a fine-tune collects from the data come sorted: the same two in the other order.
    swapped = DetectorConfig(classes=["ball", "duck"], backbone="tiny", min_size=64, max_size=64)
    predictor = initial_model(swapped, str(tmp_path / "run" / "model.pth")).roi_heads.box_predictor
    assert torch.equal(predictor.cls_score.weight, score[[0, 2, 1]])  # the background row stays first
    assert torch.equal(predictor.bbox_pred.weight.view(3, 4, -1), boxes.view(3, 4, -1)[[0, 2, 1]])
    assert "was trained for ['duck', 'ball']; its box predictor was reordered for ['ball', 'duck']" in (
        capsys.readouterr().out)
    rgb = cv2.cvtColor(np.full((48, 64, 3), 90, np.uint8), cv2.COLOR_BGR2RGB)
    before = Detector.load(tmp_path / "run").predict(rgb, 0.0)
    after = Detector(initial_model(swapped, str(tmp_path / "run" / "model.pth")), swapped).predict(rgb, 0.0)
    assert after.labels == before.labels and np.allclose(after.scores, before.scores)
    other = DetectorConfig(classes=["duck", "cube"], backbone="tiny", min_size=64, max_size=64)
    torch.manual_seed(0)
    fresh = build_model(other).roi_heads.box_predictor.cls_score.weight
    torch.manual_seed(0)
    predictor = initial_model(other, str(tmp_path / "run" / "model.pth")).roi_heads.box_predictor
    assert torch.equal(predictor.cls_score.weight[:2], score[:2])  # background and duck
    assert torch.equal(predictor.cls_score.weight[2], fresh[2])  # cube: as built
    assert ("its box predictor keeps ['duck'], ['cube'] start from a fresh initialisation, ['ball'] are dropped"
            in capsys.readouterr().out)
    unrelated = DetectorConfig(classes=["cube"], backbone="tiny", min_size=64, max_size=64)
    torch.manual_seed(0)
    fresh = build_model(unrelated).roi_heads.box_predictor.cls_score.weight
    torch.manual_seed(0)
    assert torch.equal(initial_model(unrelated, str(tmp_path / "run")).roi_heads.box_predictor.cls_score.weight, fresh)
    assert "no class of ['cube']; its box predictor was not loaded" in capsys.readouterr().out
    # a training checkpoint (a run's last.pth: no model.json beside it) names its classes in its config
    from dataclasses import asdict

    torch.save({"model": state, "config": asdict(source), "epoch": 1}, tmp_path / "last.pth")
    predictor = initial_model(swapped, str(tmp_path / "last.pth")).roi_heads.box_predictor
    assert torch.equal(predictor.cls_score.weight, score[[0, 2, 1]])
    meta = tmp_path / "run" / "model.json"
    meta.write_text(json.dumps({**json.loads(meta.read_text()), "classes": ["duck", "ball", "cube"]}))
    with pytest.raises(ValueError, match=r"cls_score\.weight has shape \(3, 256\), but the classes \['duck', 'ball', "
                                         r"'cube'\] of model\.json need \(4, 256\)"):
        initial_model(other, str(tmp_path / "run"))


def test_a_model_json_with_a_missing_or_unknown_key_names_the_file_and_keys(tmp_path):
    config = DetectorConfig(classes=["duck", "ball"], backbone="tiny", min_size=64, max_size=64)
    save_model(build_model(config), config, tmp_path / "run" / "model.pth")
    meta = tmp_path / "run" / "model.json"
    saved = json.loads(meta.read_text())
    meta.write_text(json.dumps({**{k: v for k, v in saved.items() if k != "classes"}, "colour": "red"}))
    with pytest.raises(ValueError, match=r"run/model\.json is not a detector config: missing key\(s\) \['classes'\]; "
                                         r"unknown key\(s\) \['colour'\]"):
        Detector.load(tmp_path / "run")
    with pytest.raises(ValueError, match=r"run/model\.json is not a detector config"):
        initial_model(DetectorConfig(classes=["duck", "ball"], backbone="tiny"), str(tmp_path / "run" / "model.pth"))
    meta.write_text(json.dumps({**saved, "backbone": "vgg"}))
    with pytest.raises(ValueError, match=r"run/model\.json: backbone must be one of"):
        Detector.load(tmp_path / "run")


def test_a_run_folder_is_accepted_as_weights_like_as_a_model(tmp_path):
    from kukapick.cli import main

    config = DetectorConfig(classes=["duck", "ball"], backbone="tiny", min_size=64, max_size=64)
    source = build_model(config)
    save_model(source, config, tmp_path / "run" / "model.pth")
    model = initial_model(DetectorConfig(classes=["duck", "ball"], backbone="tiny"), str(tmp_path / "run"))
    assert all(torch.equal(value, source.state_dict()[key]) for key, value in model.state_dict().items()
               if not key.endswith("num_batches_tracked"))
    tiny_dataset(tmp_path / "data" / "train", 2, seed=0)
    tiny_dataset(tmp_path / "data" / "val", 1, seed=1)
    assert main(["detector", "train", "--data", str(tmp_path / "data"), "--out", str(tmp_path / "tuned"),
                 "--weights", str(tmp_path / "run"), "--preset", "quick", "--epochs", "1", "--min-size", "64",
                 "--max-size", "64"]) == 0


def test_an_xml_naming_its_image_by_stem_or_a_stale_name_finds_the_image_beside_it(tmp_path, capsys):
    from kukapick.cli import main

    tiny_dataset(tmp_path, 7, seed=0)

    def set_filename(xml: str, filename: str) -> None:
        path = tmp_path / xml
        path.write_text(re.sub("<filename>[^<]*", f"<filename>{filename}", path.read_text()))

    set_filename("000.xml", "000")  # older LabelImg wrote the stem alone
    (tmp_path / "001.png").rename(tmp_path / "001.PNG")  # <filename> 001.png, the camera's suffix in capitals
    set_filename("002.xml", "IMG_0002.jpg")  # the image renamed to the XML's name after annotating
    (tmp_path / "003.png").rename(tmp_path / "photo.png")
    set_filename("003.xml", "photo.jpg")  # found by <filename>'s stem
    for xml in ("004.xml", "005.xml", "006.xml"):
        set_filename(xml, xml.removesuffix(".xml"))
    samples, problems = load_samples(tmp_path, ["duck", "ball"])
    assert problems == [] and [s.image_path.name for s in samples][:4] == ["000.png", "001.PNG", "002.png", "photo.png"]
    assert main(["detector", "check", "--data", str(tmp_path), "--json", str(tmp_path / "r.json")]) == 0
    out = capsys.readouterr().out
    assert f"000.xml: <filename> '000' not found, used {tmp_path / '000.png'}" in out
    assert "002.xml: <filename> 'IMG_0002.jpg' not found, used" in out and "photo.png" in out
    assert "... and 2 more XML files whose image is not the one <filename> names" in out  # the first 5 are shown
    assert len(json.loads((tmp_path / "r.json").read_text())["images_not_as_named"]) == 7
    cv2.imwrite(str(tmp_path / "000.jpg"), np.zeros((48, 64, 3), np.uint8))  # a second image for the stem '000'
    with pytest.raises(AnnotationError, match=r"000\.xml: <filename> '000' names no image here, and 000\.jpg, "
                                              r"000\.png could each be it: fix <filename>"):
        load_samples(tmp_path, ["duck", "ball"])
    (tmp_path / "000.jpg").unlink()
    cv2.imwrite(str(tmp_path / "004.jpg"), np.zeros((48, 64, 3), np.uint8))
    set_filename("004.xml", "004.png")  # names its image: the .jpg beside it is an image without XML
    assert [Path(p).name for p in check_dataset(tmp_path)["images_without_xml"]] == ["004.jpg"]
    (tmp_path / "004.jpg").unlink()
    (tmp_path / "002.png").unlink()
    with pytest.raises(AnnotationError, match=r"002\.xml: image .*IMG_0002\.jpg is missing, and there is no "
                                              r"002\.jpg/\.jpeg/\.png or IMG_0002\.jpg/\.jpeg/\.png \(any case\)"):
        load_samples(tmp_path, ["duck", "ball"])


def test_images_without_xml_are_named_by_check_and_counted_by_train_and_eval(tmp_path, capsys):
    from kukapick.cli import main

    tiny_dataset(tmp_path, 2, seed=0)
    names = [f"never_saved_{i}.png" for i in range(5)] + ["never_saved_5.JPG"]
    for name in names:  # LabelImg writes no XML for an image never saved
        cv2.imwrite(str(tmp_path / name), np.zeros((48, 64, 3), np.uint8))
    report = check_dataset(tmp_path)
    assert report["images"] == 2 and [Path(p).name for p in report["images_without_xml"]] == names
    assert main(["detector", "check", "--data", str(tmp_path)]) == 0
    shown = ", ".join(str(tmp_path / name) for name in names[:5])
    assert f"6 image(s) without XML, left out: {shown}, ...\n" in capsys.readouterr().out
    assert len(load_samples(tmp_path, ["duck", "ball"])[0]) == 2  # what train and eval call
    assert f"note: 6 image(s) in {tmp_path} have no XML and are left out" in capsys.readouterr().out


def test_eval_skip_bad_lists_each_skipped_file_and_records_it_in_the_report(tmp_path, capsys):
    from kukapick.cli import main

    config = DetectorConfig(classes=["duck", "ball"], backbone="tiny", min_size=64, max_size=64)
    save_model(build_model(config), config, tmp_path / "run" / "model.pth")
    tiny_dataset(tmp_path / "data", 1, seed=0)
    write_sample(tmp_path / "data", "bad", [BoxAnnotation("duck", 10, 10, 10, 20)])
    assert main(["detector", "eval", "--model", str(tmp_path / "run"), "--data", str(tmp_path / "data"),
                 "--skip-bad", "--json", str(tmp_path / "eval.json")]) == 0
    assert re.search(r"skipped: .*bad\.xml: object 1 \(duck\): box \(10, 10, 10, 20\) has zero area",
                     capsys.readouterr().out)
    skipped = json.loads((tmp_path / "eval.json").read_text())["skipped_files"]
    assert len(skipped) == 1 and "bad.xml: object 1 (duck)" in skipped[0]


def test_a_class_without_ground_truth_is_null_in_the_eval_json_and_n_a_when_printed(tmp_path, monkeypatch, capsys):
    import kukapick.detection.evaluate as evaluate
    from kukapick.cli import main

    config = DetectorConfig(classes=["duck", "ball"], backbone="tiny", min_size=64, max_size=64)
    save_model(build_model(config), config, tmp_path / "run" / "model.pth")
    write_sample(tmp_path / "data", "duck_only", [BoxAnnotation("duck", 10, 10, 26, 26)])
    found = {"boxes": torch.tensor([[10.0, 10, 26, 26], [30, 20, 44, 34]]), "scores": torch.tensor([0.99, 0.98]),
             "labels": torch.tensor([1, 2])}  # a ball detected where the data has none
    monkeypatch.setattr(evaluate, "predictions_of", lambda detector, image: found)
    assert main(["detector", "eval", "--model", str(tmp_path / "run"), "--data", str(tmp_path / "data"),
                 "--json", str(tmp_path / "eval.json")]) == 0
    assert "ball: AP@0.8 n/a, TP 0 FN 0 FP 1" in capsys.readouterr().out

    def refuse(constant: str) -> None:
        raise AssertionError(f"{constant} in the JSON report")  # what a strict parser refuses

    data = json.loads((tmp_path / "eval.json").read_text(), parse_constant=refuse)
    assert data["per_class"]["ball"] == {"ap_0.5": None, "ap_0.8": None, "ap_0.85": None, "ap_0.9": None, "map": None}
    assert data["per_class"]["duck"]["ap_0.8"] == pytest.approx(1.0)


def test_a_small_detection_inside_a_difficult_box_is_ignored_by_the_ap_but_a_false_positive_in_the_counts():
    # As count_matches documents: the AP's crowd rule measures the detection's own area inside the
    # difficult box (here all of it), the counts the IoU with it (0.06).
    targets = [{"boxes": torch.tensor([[100.0, 100, 120, 120], [0, 0, 40, 40]]), "labels": torch.tensor([1, 1]),
                "iscrowd": torch.tensor([0, 1])}]
    predictions = [{"boxes": torch.tensor([[0.0, 0, 10, 10], [100, 100, 120, 120]]),
                    "scores": torch.tensor([0.99, 0.98]), "labels": torch.tensor([1, 1])}]
    assert average_precision(predictions, targets, ["duck"])["ap"]["0.9"] == pytest.approx(1.0)
    assert count_matches(predictions, targets, ["duck"], 0.5, 0.8) == {"duck": {"tp": 1, "fn": 0, "fp": 1}}


def test_a_mapping_run_given_as_the_detector_is_named_so(tmp_path):
    (tmp_path / "mapping").mkdir()
    (tmp_path / "mapping" / "mapping.pth").write_bytes(b"")
    with pytest.raises(FileNotFoundError, match=r"mapping is a box-to-XY mapping run \(it holds mapping.pth\), not a detector"):
        Detector.load(tmp_path / "mapping")
