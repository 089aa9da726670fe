import json
import subprocess
import sys

from kukapick.cli import main


def test_building_the_parser_imports_neither_torch_nor_pybullet():
    # every kukapick command builds the whole parser first: `kukapick report` must not wait for torch
    code = ("import sys; from kukapick.cli import build_parser; build_parser(); "
            "print(sorted(name for name in ('torch', 'pybullet', 'sklearn') if name in sys.modules))")
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip() == "[]"


def test_env_demo_prints_success_count_and_writes_json(tmp_path, capsys):
    report = tmp_path / "demo.json"
    assert main(["env", "demo", "--episodes", "2", "--json", str(report)]) == 0
    assert "scripted oracle picked" in capsys.readouterr().out
    summary = json.loads(report.read_text())
    assert summary["episodes"] == 2 and 0 <= summary["successes"] <= 2
    assert sum(c["episodes"] for c in summary["per_class"].values()) == 2


def test_env_render_writes_pngs(tmp_path):
    assert main(["env", "render", "--out", str(tmp_path)]) == 0
    assert {p.name for p in tmp_path.iterdir()} >= {"detector_rgb.png", "observer_depth.png"}


def test_bad_episode_count_is_rejected(capsys):
    import pytest

    with pytest.raises(SystemExit) as exit_info:
        main(["env", "demo", "--episodes", "0"])
    assert exit_info.value.code == 2
    assert "positive" in capsys.readouterr().err
