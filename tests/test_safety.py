"""Our PyTorch checkpoints are unpickled with ``torch.load(..., weights_only=True)`` and LabelImg XML is
parsed with defusedxml: a file that would run code or expand entities is refused with an error naming it."""

import re
from pathlib import Path

import numpy as np
import pytest
import torch

from kukapick.detection.labelimg import AnnotationError, read_xml
from kukapick.detection.model import load_state_dict_file
from kukapick.mapping.box_to_xy import MappingSet
from kukapick.sanet.train import load_model

UNPICKLED: list[str] = []


def _run_on_unpickling() -> dict:
    UNPICKLED.append("ran")
    return {}


class _RunsCode:
    """Unpickling this calls :func:`_run_on_unpickling`, as a hostile checkpoint would call anything."""

    def __reduce__(self):
        return _run_on_unpickling, ()


@pytest.mark.parametrize(("load", "message"), [(load_state_dict_file, "is not a torch weights file"),
                                               (MappingSet.load, "is not a mapping model"),
                                               (load_model, "is not an SA-Net checkpoint")])
def test_a_checkpoint_that_would_run_code_is_refused_unrun(tmp_path: Path, load, message):
    path = tmp_path / "hostile.pth"
    torch.save({"model": _RunsCode(), "models": _RunsCode(), "config": _RunsCode(), "state_dict": _RunsCode()}, path)
    UNPICKLED.clear()
    with pytest.raises(ValueError, match=f"hostile.pth {message} \\(UnpicklingError: weights_only=True refuses what it"
                                         " holds: Unsupported global: GLOBAL test_safety._run_on_unpickling was not an"
                                         " allowed global by default\\)"):
        load(path)
    assert not UNPICKLED


@pytest.mark.parametrize("load", [load_state_dict_file, MappingSet.load, load_model])
@pytest.mark.parametrize(("content", "error"), [(b"hello world", "KeyError"), (bytes(range(256)) * 4, "UnpicklingError"),
                                                (b"", "EOFError: empty or cut short")])
def test_a_file_that_is_no_checkpoint_is_named_by_every_loader(tmp_path: Path, load, content, error):
    path = tmp_path / "foreign.pt"
    path.write_bytes(content)
    with pytest.raises(ValueError, match=f"foreign.pt is not .* \\({error}"):
        load(path)


def test_xml_with_entities_is_refused_naming_the_file(tmp_path: Path):
    path = tmp_path / "bomb.xml"
    path.write_text('<?xml version="1.0"?>\n<!DOCTYPE annotation [<!ENTITY lol "lol"><!ENTITY lol2 "&lol;&lol;">]>\n'
                    "<annotation><filename>&lol2;</filename><size><width>4</width><height>4</height>"
                    "<depth>3</depth></size></annotation>\n")
    with pytest.raises(AnnotationError, match=r"bomb\.xml: refused, it declares entities or external references \(EntitiesForbidden"):
        read_xml(path)


def _with_data(source: Path, target: Path, edit) -> Path:
    """A copy of the DQN zip ``source`` whose ``data`` JSON ``edit`` changed."""
    import json
    import zipfile

    with zipfile.ZipFile(source) as original, zipfile.ZipFile(target, "w") as copy:
        for name in original.namelist():
            content = original.read(name)
            if name == "data":
                data = json.loads(content)
                edit(data)
                content = json.dumps(data).encode()
            copy.writestr(name, content)
    return target


def test_a_dqn_zip_is_read_without_unpickling_or_importing_anything(tmp_path: Path):
    import base64
    import pickle
    import sys

    from kukapick.agents.evaluate import load_policy
    from kukapick.agents.policy_file import PolicyFileError
    from kukapick.mapping.run_pipeline import SHIPPED_DQN

    payload = base64.b64encode(pickle.dumps(_RunsCode())).decode()
    (tmp_path / "planted_module.py").write_text("import sys\nsys.modules[__name__].RAN = True\n")
    sys.path.insert(0, str(tmp_path))
    try:
        def hostile(data):  # pickles SB3's loader would unpickle, and an env id gym.make would import
            data["lr_schedule"][":serialized:"] = payload
            data["extra"] = {":type:": "<class 'object'>", ":serialized:": payload}
            data["env"] = "planted_module:Planted-v0"
        UNPICKLED.clear()
        model, obs_mode = load_policy(_with_data(SHIPPED_DQN, tmp_path / "hostile.zip", hostile))
        assert obs_mode == "state" and model.action_space.n == 7
        assert not UNPICKLED and "planted_module" not in sys.modules
    finally:
        sys.path.remove(str(tmp_path))
    shipped, _ = load_policy(SHIPPED_DQN)
    observation = np.linspace(-0.2, 0.6, 10, dtype=np.float32)
    assert model.predict(observation)[0] == shipped.predict(observation)[0]

    def huge_dtype(data):  # a subarray dtype would allocate its square
        data["observation_space"]["dtype"] = "(20000,20000)f8"
    with pytest.raises(PolicyFileError, match=r"dtype '\(20000,20000\)f8' is not float32 or float64"):
        load_policy(_with_data(SHIPPED_DQN, tmp_path / "dtype.zip", huge_dtype))

    def other_kwargs(data):
        data["policy_kwargs"] = {"net_arch": [64, 64], "features_extractor_class": "Evil"}
    with pytest.raises(PolicyFileError, match=r"policy_kwargs \['features_extractor_class'\] would need SB3's unpickling"):
        load_policy(_with_data(SHIPPED_DQN, tmp_path / "kwargs.zip", other_kwargs))

    def narrower(data):  # the weights are of a 64 x 64 network
        data["policy_kwargs"] = {"net_arch": [32]}
    with pytest.raises(PolicyFileError, match=r"its policy.pth holds 10638 weights; a DQN MLP policy of layers"
                                              r" \[10, 32, 7\] holds 1166"):
        load_policy(_with_data(SHIPPED_DQN, tmp_path / "narrower.zip", narrower))


@pytest.mark.parametrize(("edit", "message"), [
    (lambda data: data["policy_kwargs"].update(net_arch=[8192] * 16), "holds 10638 weights; a DQN MLP policy of layers"),
    (lambda data: data["action_space"].update(n="1e999"), "action_space's n '1e999' is not a count"),
    (lambda data: data["observation_space"].update(_shape="[" * 100_000), "observation_space's _shape '[[[["),
    (lambda data: data.update(num_timesteps=float("inf")), "num_timesteps inf is not a finite number"),
    (lambda data: data["policy_kwargs"].update(net_arch=None), None),  # SB3's default, 64 x 64: it loads
])
def test_a_crafted_dqn_zip_is_refused_by_name_before_anything_large_is_built(tmp_path: Path, edit, message):
    from kukapick.agents.evaluate import load_policy
    from kukapick.agents.policy_file import PolicyFileError
    from kukapick.mapping.run_pipeline import SHIPPED_DQN

    crafted = _with_data(SHIPPED_DQN, tmp_path / "crafted.zip", edit)
    if message is None:
        assert load_policy(crafted)[0].action_space.n == 7
        return
    with pytest.raises(PolicyFileError, match=re.escape(message)):
        load_policy(crafted)


def test_a_dqn_zip_member_is_read_only_up_to_its_cap(tmp_path: Path, monkeypatch):
    import kukapick.agents.policy_file as policy_file
    from kukapick.mapping.run_pipeline import SHIPPED_DQN

    monkeypatch.setattr(policy_file, "MAX_WEIGHTS_BYTES", 1024)  # the shipped weights are larger
    with pytest.raises(policy_file.PolicyFileError, match="its policy.pth unpacks to more than"):
        policy_file.read_dqn_policy(SHIPPED_DQN)
