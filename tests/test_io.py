"""Every file kukapick writes goes through a temporary file and a rename (``kukapick.io``)."""

import os
import stat
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pytest  # noqa: E402

import kukapick.io as kio  # noqa: E402


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path, monkeypatch):
    target = tmp_path / "report.json"
    target.write_text("old")

    def fails(source, destination):
        raise OSError("disk full")
    monkeypatch.setattr(kio.os, "replace", fails)
    with pytest.raises(OSError, match="disk full"):
        kio.write_json_atomic(target, {"new": 1})
    assert target.read_text() == "old" and sorted(tmp_path.iterdir()) == [target]


def test_an_atomic_write_replaces_the_file_with_the_usual_permissions(tmp_path):
    target = tmp_path / "nested" / "model.bin"
    kio.write_bytes_atomic(target, b"first")
    kio.write_bytes_atomic(target, b"second")
    mask = os.umask(0)
    os.umask(mask)
    assert target.read_bytes() == b"second" and sorted(target.parent.iterdir()) == [target]
    assert stat.S_IMODE(target.stat().st_mode) == 0o666 & ~mask  # not mkstemp's 0600


def test_a_figure_is_saved_through_a_temporary_file_and_closed(tmp_path, monkeypatch):
    renamed = []
    monkeypatch.setattr(kio.os, "replace", lambda source, destination: renamed.append(destination) or os.rename(source, destination))
    figure = plt.figure()
    kio.save_figure_atomic(figure, tmp_path / "curve.png")
    assert renamed == [tmp_path / "curve.png"]
    assert (tmp_path / "curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not plt.fignum_exists(figure.number)


def test_a_saver_stopped_midway_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    target = tmp_path / "last.zip"
    target.write_bytes(b"old")

    def stopped(path):  # torch.save or SB3's save, cut short by Ctrl-C
        assert path.endswith(".zip")  # SB3 would append .zip to a path without it
        with open(path, "wb") as file:
            file.write(b"ne")
        raise KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):
        kio.save_atomic(stopped, target)
    assert target.read_bytes() == b"old" and sorted(tmp_path.iterdir()) == [target]
    kio.save_atomic(lambda path: Path(path).write_bytes(b"new"), target)
    assert target.read_bytes() == b"new" and sorted(tmp_path.iterdir()) == [target]


def test_a_json_file_that_is_not_utf8_is_named(tmp_path):
    (tmp_path / "report.json").write_bytes(b"\xff\xfe{\x00}\x00")  # saved as UTF-16
    with pytest.raises(ValueError, match=r"report.json is not valid JSON"):
        kio.read_json(tmp_path / "report.json")
