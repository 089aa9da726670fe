"""The ``./run`` entry point's checks before it installs anything."""

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_a_new_venv_is_refused_up_front_where_the_disk_is_too_full(tmp_path: Path) -> None:
    venv = tmp_path / "not_yet" / "venv"
    env = dict(os.environ, KUKAPICK_VENV=str(venv), PYTHON=sys.executable,
               KUKAPICK_INSTALL_NEEDS_GB="1000000")  # more than any disk here has free
    result = subprocess.run(["bash", str(ROOT / "run"), "test"], env=env, capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 1
    assert "needs about 1000000 GB free" in result.stderr
    assert str(tmp_path) in result.stderr  # the disk it measured: the venv's nearest existing folder
    assert not venv.exists() and not venv.parent.exists()
