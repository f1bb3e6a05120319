"""Integrity check of a Stage-A cache: versions, version hash, manifest checksum, timestamps, every episode
file's presence, checksum, arrays, shapes, dtypes and NaN / inf, and temporary files a killed build left. Every
problem names its file."""

from __future__ import annotations

import zipfile
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from lerobot_saivla.cache.identity import version_hash
from lerobot_saivla.cache.store import (
    CACHE_FORMAT_VERSION,
    MANIFEST,
    CacheError,
    manifest_checksum,
    read_manifest,
    sha256_file,
)
from lerobot_saivla.utils.locks import LOCK_SUFFIX, held_by_another


def _timestamp_problem(value, what: str) -> str | None:
    try:
        moment = datetime.fromisoformat(value)
    except (TypeError, ValueError):
        return f"{what}: timestamp {value!r} is not ISO 8601"
    if moment.tzinfo is None or moment > datetime.now(UTC):
        return f"{what}: timestamp {value} is in the future or has no time zone"
    return None


def stale_temporary_files(cache_dir: str | Path, clean: bool = False) -> tuple[list[str], bool]:
    """(problems, a build is running) about the ``.*.tmp`` files a build writes before renaming them: with a build
    still running (one of the folder's writer locks held) that is the problem and nothing is touched; left by a
    killed build they are problems, or with ``clean`` removed."""
    cache_dir = Path(cache_dir)
    temporary = sorted(cache_dir.rglob(".*.tmp"))
    running = [holder for lock in sorted(cache_dir.glob(f".*{LOCK_SUFFIX}"))
               if (holder := held_by_another(lock, lock_file=lock)) is not None]  # fmt: skip
    if running:
        pids = ", ".join(str(holder.get("pid", "?")) for holder in running)
        return [f"a build is writing this cache now (pid {pids}): validate it once it has finished"], True
    if not clean:
        return [f"{file.relative_to(cache_dir)}: temporary file left by a killed build; `saivla cache validate "
                f"--clean {cache_dir}` removes it" for file in temporary], False  # fmt: skip
    for file in temporary:
        file.unlink(missing_ok=True)
    return [], False


def validate_cache(cache_dir: str | Path, manifest_name: str = MANIFEST, clean: bool = False) -> list[str]:
    """All problems found (empty: the cache is sound). ``clean`` removes the temporary files of a killed build
    (`stale_temporary_files`)."""
    cache_dir = Path(cache_dir)
    path = cache_dir / manifest_name
    temporary_problems, building = stale_temporary_files(cache_dir, clean)
    if building:
        return temporary_problems
    try:
        manifest = read_manifest(path)
    except CacheError as error:
        return [str(error), *temporary_problems]
    problems = list(temporary_problems)
    name = path.name
    if manifest.get("format_version") != CACHE_FORMAT_VERSION:
        problems.append(f"{name}: format_version {manifest.get('format_version')!r} ≠ {CACHE_FORMAT_VERSION}")
    if manifest.get("checksum") != manifest_checksum(manifest):
        problems.append(f"{name}: manifest checksum mismatch (the manifest was edited or corrupted)")
    identity = manifest.get("identity", {})
    if manifest.get("version_hash") != version_hash(identity):
        problems.append(f"{name}: version_hash does not match its identity fields")
    if not manifest.get("complete"):
        problems.append(f"{name}: the build has not finished (rerun `saivla cache build`, it resumes)")
    if problem := _timestamp_problem(manifest.get("timestamp"), name):
        problems.append(problem)
    expected_episodes = manifest.get("dataset_fingerprint", {}).get("total_episodes")
    if manifest.get("complete") and "shard" not in manifest and len(manifest["episodes"]) != expected_episodes:
        problems.append(f"{name}: {len(manifest['episodes'])} episodes cached, the dataset has {expected_episodes}")
    n_layers, d = len(identity.get("layers", [])), identity.get("d")
    n_variants = 1 + int(manifest.get("variants", {}).get("count", 0))
    for key, entry in manifest.get("episodes", {}).items():
        file = cache_dir / entry["file"]
        label = entry["file"]
        if problem := _timestamp_problem(entry.get("timestamp"), label):
            problems.append(problem)
        if not file.exists():
            problems.append(f"{label}: missing (episode {key})")
            continue
        if sha256_file(file) != entry["sha256"]:
            problems.append(f"{label}: checksum mismatch (corrupted or replaced file)")
        try:
            with np.load(file) as data:
                arrays = {k: data[k] for k in data.files}
        except (OSError, ValueError, zipfile.BadZipFile, EOFError) as error:
            problems.append(f"{label}: unreadable ({type(error).__name__}: {error}); truncated or corrupted")
            continue
        expected_keys = {f"layer_{i}" for i in range(n_layers)} | {"mask", "call_frames", "variant_seeds"}
        if manifest.get("roi_meta") is not None:
            expected_keys |= {"roi_boxes", "roi_confidence"}
        if set(arrays) != expected_keys:
            problems.append(f"{label}: arrays {sorted(arrays)}, expected {sorted(expected_keys)}")
            continue
        calls = len(entry["call_frames"])
        if list(arrays["call_frames"]) != entry["call_frames"]:
            problems.append(f"{label}: call_frames differ from the manifest")
        mask = arrays["mask"]
        if mask.dtype != np.bool_ or mask.ndim != 3 or mask.shape[:2] != (calls, n_variants):
            problems.append(f"{label}: mask {mask.dtype} {mask.shape}, expected bool ({calls}, {n_variants}, T)")
            continue
        if manifest.get("roi_meta") is not None:
            shapes = {"roi_boxes": (calls, 2, 4), "roi_confidence": (calls, 2)}
            for key, shape in shapes.items():
                if arrays[key].shape != shape or not np.isfinite(arrays[key]).all():
                    problems.append(f"{label}: {key} {arrays[key].shape}, expected finite {shape}")
        for i in range(n_layers):
            layer = arrays[f"layer_{i}"]
            if layer.dtype != np.float16:
                problems.append(f"{label}: layer_{i} is {layer.dtype}, expected float16")
            if layer.shape != (*mask.shape, d):
                problems.append(f"{label}: layer_{i} shape {layer.shape}, expected {(*mask.shape, d)}")
            elif not np.isfinite(layer[mask]).all():
                problems.append(f"{label}: layer_{i} contains NaN or inf")
    return problems
