"""Our PyTorch checkpoints are unpickled with ``torch.load(..., weights_only=True)`` and LabelImg XML is
parsed with defusedxml: a file that would run code or expand entities is refused with an error naming it."""

from pathlib import Path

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


def test_a_dqn_zip_loads_without_unpickling_its_data(tmp_path: Path):
    import base64
    import pickle

    from kukapick.agents.evaluate import load_policy
    from kukapick.mapping.run_pipeline import SHIPPED_DQN

    payload = base64.b64encode(pickle.dumps(_RunsCode())).decode()

    def hostile_schedule(data):  # a part SB3 would unpickle, in place of the learning-rate schedule
        data["lr_schedule"][":serialized:"] = payload
    UNPICKLED.clear()
    model, obs_mode = load_policy(_with_data(SHIPPED_DQN, tmp_path / "schedule.zip", hostile_schedule))
    assert obs_mode == "state" and model.action_space.n == 7 and not UNPICKLED

    def extra_part(data):
        data["extra"] = {":type:": "<class 'object'>", ":serialized:": payload}
    with pytest.raises(ValueError, match=r"extra.zip: its 'extra' is a pickled object \(<class 'object'>\); kukapick"
                                         " does not unpickle model files"):
        load_policy(_with_data(SHIPPED_DQN, tmp_path / "extra.zip", extra_part))
    assert not UNPICKLED
