"""Artifact writing (every file kukapick produces is written to a temporary file and renamed) and reading,
and the comparison of the settings a run or a dataset was made with against a command's."""

from __future__ import annotations

import io
import json
import os
import pickle
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any


def write_bytes_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that a reader sees either the old file or the whole new one."""
    save_atomic(lambda temporary: Path(temporary).write_bytes(data), path)


def save_atomic(saver: Callable[[str], Any], path: Path) -> None:
    """``saver(temp)`` (``torch.save``, an SB3 model's ``save``: writers that take a path), then the temp
    file renamed to ``path``; the temp file ends in ``path``'s suffix, which SB3 would otherwise append."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=f".tmp{path.suffix}")
    os.close(handle)
    try:
        saver(temporary)
        os.chmod(temporary, 0o666 & ~_umask())  # mkstemp creates 0600; give the usual permissions
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def save_figure_atomic(figure: Any, path: Path, dpi: int = 100) -> None:
    """Save a matplotlib figure as PNG, atomically, then close it."""
    import matplotlib.pyplot as plt

    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=dpi)
    write_bytes_atomic(path, buffer.getvalue())
    plt.close(figure)


def read_json(path: Path) -> Any:
    """``path``'s JSON; a file that is not JSON (a hand edit gone wrong, say) raises ValueError naming it."""
    try:
        return json.loads(Path(path).read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:  # a hand edit saved as UTF-16, say
        raise ValueError(f"{path} is not valid JSON: {error}") from error


def write_json_atomic(path: Path, payload: Any) -> None:
    """Write ``payload`` as indented JSON, atomically."""
    write_bytes_atomic(path, (json.dumps(payload, indent=2, sort_keys=True) + "\n").encode())


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def settings_changes(saved: dict, wanted: dict, prefix: str = "") -> list[str]:
    """``"key: saved -> wanted"`` for every setting (nested keys dotted) in which two settings dicts differ:
    what a folder's earlier run or recording was made with, against what the command asks for now."""
    changes = []
    for key in sorted(saved.keys() | wanted.keys()):
        old, new = saved.get(key), wanted.get(key)
        if isinstance(old, dict) and isinstance(new, dict):
            changes += settings_changes(old, new, f"{prefix}{key}.")
        elif old != new:
            changes.append(f"{prefix}{key}: {old!r} -> {new!r}")
    return changes


def load_torch_file(path: Path, what: str, map_location: str = "cpu") -> Any:
    """``torch.load(path, weights_only=True)``: only tensors and plain containers unpickle, so a file
    cannot run code; a truncated, foreign or hostile file (or a folder) is a ValueError naming ``path``
    as not ``what`` (a raw PytorchStreamReader error names neither)."""
    import torch  # here: the CLI's parser imports no torch

    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except Exception as error:  # noqa: BLE001 - a foreign file raises anything: KeyError (text), IndexError (noise), ...
        raise ValueError(f"{path} is not {what} ({_load_failure(error)})") from error


def _load_failure(error: Exception) -> str:
    """What ``torch.load`` said, short: for a refused object only the unpickler's reason (torch's own text
    goes on to suggest ``weights_only=False``, which would run the file's code)."""
    if isinstance(error, pickle.UnpicklingError):
        reason = str(error).partition("WeightsUnpickler error:")[2].strip().split("\n")[0].split(". ")[0]
        return f"UnpicklingError: weights_only=True refuses what it holds: {reason or 'not tensors'}"
    return f"{type(error).__name__}: {error}" if str(error) else f"{type(error).__name__}: empty or cut short"
