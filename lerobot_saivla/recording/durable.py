"""Durable points of a dataset being generated: what survives ``kill -9`` (issue: crash safety, item 1).

LeRobot's writer keeps a dataset consistent only at ``finalize``: it streams the episodes' frames into one open
parquet file (footer at close), buffers their metadata rows, yet rewrites ``meta/info.json`` (totals) and
``meta/stats.json`` after every episode. A killed writer thus leaves a footerless data file and totals that count
episodes nowhere listed. `saivla generate` therefore finalizes every ``durable_every`` episodes and records a
**durable point**: one atomically written file (``meta/.saivla_durable.json``) holding the data, video and episode
metadata files that exist then and the content of ``info.json``, ``stats.json``, ``tasks.parquet`` and
``meta/saivla.json`` (the seeds). After a resume LeRobot starts new files, so a later kill only adds files and
rewrites those four; `restore_durable_point` deletes the additions and writes the four back: the dataset is the one
of the last durable point, every episode finished before it kept, the partial ones dropped (their seeds are run
again, so no seed is recorded twice).
"""

from __future__ import annotations

import base64
import json
import logging
import shutil
from pathlib import Path

from lerobot_saivla.utils.io import atomic_write, atomic_write_json

logger = logging.getLogger(__name__)

DURABLE_FILE = "meta/.saivla_durable.json"
WRITTEN_DIRS = ("data", "videos", "meta/episodes")  # where LeRobot's writer adds files
REWRITTEN_FILES = ("meta/info.json", "meta/stats.json", "meta/tasks.parquet", "meta/saivla.json")
TEMPORARY_DIRS = ("images",)  # LeRobot's per-episode frame folders before encoding


def _written_files(root: Path) -> dict[str, int]:
    """{relative path: size in bytes} of the files LeRobot's writer adds."""
    return {
        str(path.relative_to(root)): path.stat().st_size for folder in WRITTEN_DIRS if (root / folder).is_dir()
        for path in sorted((root / folder).rglob("*")) if path.is_file()
    }  # fmt: skip


def save_durable_point(root: str | Path) -> dict:
    """Record the finalized dataset at ``root`` as its durable point (one atomic write: the commit); returns it."""
    root = Path(root)
    point = {
        "version": 1,
        "files": _written_files(root),
        "contents": {
            name: base64.b64encode((root / name).read_bytes()).decode() if (root / name).is_file() else None
            for name in REWRITTEN_FILES
        },
    }
    point["total_episodes"] = json.loads(base64.b64decode(point["contents"]["meta/info.json"]))["total_episodes"]
    atomic_write_json(root / DURABLE_FILE, point)
    return point


def durable_seeds(root: str | Path) -> list[int]:
    """Seeds of the episodes the dataset at ``root`` keeps at its durable point (none without one, or before its
    first episode): what a ``kill -9`` cannot lose."""
    try:
        point = json.loads((Path(root) / DURABLE_FILE).read_text())
    except (OSError, ValueError):
        return []
    meta = point["contents"].get("meta/saivla.json")
    return [episode["seed"] for episode in json.loads(base64.b64decode(meta))["episodes"]] if meta else []


def restore_durable_point(root: str | Path) -> int:
    """Roll the dataset at ``root`` back to its durable point (no-op without one): delete the files added since, and
    write back the meta files it recorded. Returns how many episodes the totals counted beyond it (dropped). Raises
    when a file of the durable point is missing: the dataset was damaged otherwise than by a kill."""
    root = Path(root)
    path = root / DURABLE_FILE
    if not path.is_file():
        return 0
    point = json.loads(path.read_text())
    present = _written_files(root)
    changed = [name for name, size in point["files"].items() if present.get(name) != size]
    if changed:
        raise FileNotFoundError(
            f"{root} lost or changed files it had at its last durable point ({len(changed)}, e.g. {changed[0]}): "
            "not the trace of a killed generator. Regenerate the dataset into a new --root."
        )
    added = [name for name in present if name not in point["files"]]
    info = root / "meta" / "info.json"
    try:
        counted = json.loads(info.read_text())["total_episodes"]
    except (OSError, ValueError, KeyError):
        counted = point["total_episodes"]  # info.json itself cut by the kill
    for name in added:
        (root / name).unlink()
    for folder in TEMPORARY_DIRS:
        shutil.rmtree(root / folder, ignore_errors=True)
    for name, content in point["contents"].items():
        if content is None:
            (root / name).unlink(missing_ok=True)
        else:
            data = base64.b64decode(content)
            atomic_write(root / name, lambda file, data=data: file.write(data), binary=True)
    dropped = max(0, counted - point["total_episodes"])
    if added or dropped:
        logger.warning(
            "%s: back to its last durable point (%d episodes): removed %d files and %d unfinished episodes a killed "
            "run left; their seeds run again.", root, point["total_episodes"], len(added), dropped,
        )  # fmt: skip
    return dropped
