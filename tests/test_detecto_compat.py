"""Checkpoints stay compatible with detecto 1.2.2 both ways (detecto runs offline on a fake cache file)."""

import numpy as np
import pytest
import torch

pytest.importorskip("detecto")


@pytest.fixture
def offline_detecto(tmp_path, monkeypatch):
    """detecto's Model() always builds torchvision's COCO-pretrained ResNet-50 and would download it:
    place a file of that name (random weights of the right shapes) in a temporary torch hub cache."""
    import torchvision

    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    checkpoints = tmp_path / "torch" / "hub" / "checkpoints"
    checkpoints.mkdir(parents=True)
    coco = torchvision.models.detection.fasterrcnn_resnet50_fpn(weights=None, weights_backbone=None)
    torch.save(coco.state_dict(), checkpoints / "fasterrcnn_resnet50_fpn_coco-258fb6c6.pth")
    from detecto.core import Model

    return Model


# detecto 1.2.2 builds its model with torchvision's pre-0.13 ``pretrained=`` arguments; the warnings are its own.
@pytest.mark.filterwarnings("ignore:The parameter 'pretrained' is deprecated:UserWarning",
                            "ignore:Arguments other than a weight enum:UserWarning")
def test_ours_loads_in_detecto_and_detectos_loads_in_ours(tmp_path, offline_detecto):
    from kukapick.detection.model import Detector, DetectorConfig, build_model, save_model

    image = np.random.default_rng(0).integers(0, 255, (96, 128, 3), dtype=np.uint8)

    config = DetectorConfig(classes=["duck", "ball"], backbone="resnet50")
    ours = build_model(config)
    save_model(ours, config, tmp_path / "ours" / "model.pth")
    loaded_by_detecto = offline_detecto.load(str(tmp_path / "ours" / "model.pth"), ["duck", "ball"])
    for name, tensor in loaded_by_detecto._model.state_dict().items():
        if not name.endswith("num_batches_tracked"):
            assert torch.equal(tensor, ours.state_dict()[name]), name

    theirs = offline_detecto(["duck", "ball"])
    theirs.save(str(tmp_path / "detecto.pth"))
    detector = Detector.load(tmp_path / "detecto.pth", classes=["duck", "ball"])
    assert detector.config.input_normalisation == "detecto"
    expected = theirs._get_raw_predictions(image)[0]
    with torch.no_grad():
        ours_out = detector.model([detector.to_tensor(image)])[0]
    assert torch.allclose(ours_out["boxes"], expected["boxes"], atol=1e-3)
    assert torch.allclose(ours_out["scores"], expected["scores"], atol=1e-4)
