"""Atomic file writes shared by every layer (datasets' meta, caches, checkpoints, reports): readers see the old file
or the whole new one, never a partial write, also when the writing process is killed."""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import numpy as np


def jsonable(value: Any) -> Any:
    """``value`` with numpy arrays and scalars turned into lists and Python numbers, keys into strings."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write(path: Path, write: Callable[[IO], None], binary: bool = False) -> None:
    """Call ``write(file)`` on a temp file in ``path``'s folder, fsync, then rename it to ``path``: readers see the
    old file or the whole new one, never a partial write (also when the process is killed). The file gets the
    permissions a plain ``open`` would give it (mkstemp's are owner-only)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(handle, "wb" if binary else "w") as file:
            write(file)
            file.flush()
            os.fsync(file.fileno())
        os.chmod(temp, 0o666 & ~_umask())
        os.replace(temp, path)
    except BaseException:
        Path(temp).unlink(missing_ok=True)
        raise


def atomic_savefig(figure: Any, path: Path, dpi: int = 100) -> Path:
    """Save a matplotlib ``figure`` as PNG at ``path`` atomically (`atomic_write`): a plot being rewritten by a
    killed run is the old plot or the new one, never a truncated PNG. Returns ``path``."""
    path = Path(path)
    atomic_write(path, lambda file: figure.savefig(file, format="png", dpi=dpi), binary=True)
    return path


def atomic_write_json(path: Path, payload: dict) -> None:
    """Write ``payload`` as JSON to ``path`` atomically (`atomic_write`)."""
    atomic_write(path, lambda file: json.dump(jsonable(payload), file, indent=2))
