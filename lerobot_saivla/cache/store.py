"""On-disk format of the Stage-A cache (Appendix "Cache Schema"), atomic writes, look-ups and shard merge.

    <cache>/manifest.json                    schema fields, identity + version_hash, episodes, checksum
    <cache>/manifest.shard-I-of-S.json       the same for one shard (merged into manifest.json by `merge_shards`)
    <cache>/episodes/episode_000042.npz      one episode (uncompressed npz):
        layer_<l>      (C, V, T, d) float16   hidden states of Cerebrum call c, prompt variant v (0 = canonical)
        mask           (C, V, T) bool         real tokens (right-padded to the episode's longest prompt)
        call_frames    (C,) int64             frame index (within the episode) of each Cerebrum call
        variant_seeds  (C, V) int64           prompt-augmentation seed of each variant (-1: canonical)

Every file is written to a temp file in the same folder and renamed, so a killed run leaves only whole files (and
perhaps a ``.*.tmp`` file, which ``saivla cache validate --clean`` removes); the manifest is rewritten after every
episode, so a restarted run skips what is done. Readers check each episode file's SHA-256 against the manifest the
first time they load it.
"""

from __future__ import annotations

import bisect
import hashlib
import io
import json
import zipfile
from collections import OrderedDict
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import torch

from lerobot_saivla.utils.io import atomic_write, atomic_write_json

CACHE_FORMAT_VERSION = 1
MANIFEST = "manifest.json"


class CacheError(ValueError):
    """A cache is missing, incomplete, corrupt or built for another Cerebrum configuration."""


def shard_manifest_name(index: int, count: int) -> str:
    return f"manifest.shard-{index:03d}-of-{count:03d}.json"


def episode_file(episode_index: int) -> str:
    return f"episodes/episode_{episode_index:06d}.npz"


def now_iso() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as file:
        for block in iter(lambda: file.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def manifest_checksum(manifest: dict) -> str:
    body = {key: value for key, value in manifest.items() if key != "checksum"}
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()


def write_manifest(path: Path, manifest: dict) -> None:
    manifest = dict(manifest)
    manifest["checksum"] = manifest_checksum(manifest)
    atomic_write_json(path, manifest)


def read_manifest(path: Path) -> dict:
    if not path.exists():
        raise CacheError(f"No cache manifest at {path}; build the cache with `saivla cache build` first.")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise CacheError(f"{path} is not valid JSON ({error}); rebuild or restore the cache manifest.") from error


def write_episode(cache_dir: Path, episode_index: int, arrays: dict[str, np.ndarray]) -> tuple[str, str]:
    """Write one episode file atomically; returns (relative path, sha256)."""
    relative = episode_file(episode_index)
    path = cache_dir / relative
    atomic_write(path, lambda file: np.savez(file, **arrays), binary=True)
    return relative, sha256_file(path)


def merge_shards(cache_dir: str | Path) -> dict:
    """Merge ``manifest.shard-*.json`` into ``manifest.json``, checking that every shard was built with the same
    version hash and dataset, that no episode appears twice and that the shards cover the whole dataset."""
    cache_dir = Path(cache_dir)
    parts = sorted(cache_dir.glob("manifest.shard-*-of-*.json"))
    if not parts:
        raise CacheError(f"No shard manifests (manifest.shard-*-of-*.json) in {cache_dir}.")
    manifests = [read_manifest(path) for path in parts]
    first = manifests[0]
    count = first["shard"]["count"]
    problems = []
    for path, manifest in zip(parts, manifests, strict=True):
        for key in ("version_hash", "dataset_id", "dataset_fingerprint"):
            if manifest.get(key) != first.get(key):
                problems.append(f"{path.name}: {key} {manifest.get(key)!r} differs from {parts[0].name}'s")
        if manifest["shard"]["count"] != count:
            problems.append(f"{path.name}: built as one of {manifest['shard']['count']} shards, not {count}")
        if not manifest.get("complete"):
            problems.append(f"{path.name}: shard {manifest['shard']['index']} has not finished")
    indices = sorted(m["shard"]["index"] for m in manifests)
    if indices != list(range(count)):
        problems.append(f"expected shards 0..{count - 1}, found {indices}")
    episodes: dict[str, dict] = {}
    for path, manifest in zip(parts, manifests, strict=True):
        for key, entry in manifest["episodes"].items():
            if key in episodes:
                problems.append(f"episode {key} is in more than one shard ({path.name})")
            episodes[key] = entry
    expected = first["dataset_fingerprint"]["total_episodes"]
    if len(episodes) != expected:
        problems.append(f"the shards hold {len(episodes)} episodes, the dataset has {expected}")
    if problems:
        raise CacheError("Cannot merge the cache shards:\n  " + "\n  ".join(problems))
    merged = {key: value for key, value in first.items() if key not in ("shard", "episodes", "checksum")}
    merged["episodes"] = dict(sorted(episodes.items(), key=lambda item: int(item[0])))
    merged["complete"] = True
    merged["merged_from"] = [path.name for path in parts]
    write_manifest(cache_dir / MANIFEST, merged)
    return merged


class CacheReader:
    """Look-ups of cached Cerebrum features by the batch's global frame ``index`` (Stage B).

    The features of a frame are those of the latest Cerebrum call at or before it within its episode: the staleness
    the policy sees online. Episode files are loaded on demand and kept in an LRU of at most ``max_episodes`` and
    ``max_bytes``: random training batches touch a new episode per sample, so an LRU smaller than the dataset reloads
    about one file per sample; the defaults hold a standard set's whole cache (300 episodes, ~0.2 GB).
    """

    def __init__(self, cache_dir: str | Path, max_episodes: int = 1024, max_bytes: int = 2 * 1024**3) -> None:
        self.cache_dir = Path(cache_dir)
        if not (self.cache_dir / MANIFEST).exists() and list(self.cache_dir.glob("manifest.shard-*.json")):
            raise CacheError(
                f"The cache in {self.cache_dir} is incomplete: it holds shard manifests only. Run "
                f"`saivla cache merge {self.cache_dir}` once every shard has finished."
            )
        self.manifest = read_manifest(self.cache_dir / MANIFEST)
        if self.manifest.get("format_version") != CACHE_FORMAT_VERSION:
            raise CacheError(
                f"{self.cache_dir} has cache format {self.manifest.get('format_version')!r}; this lerobot_saivla "
                f"reads format {CACHE_FORMAT_VERSION}. Rebuild it with `saivla cache build`."
            )
        if not self.manifest.get("complete"):
            raise CacheError(
                f"The cache in {self.cache_dir} is incomplete (an interrupted or sharded build): rerun "
                "`saivla cache build` (it resumes) or `saivla cache merge` for shards."
            )
        entries = sorted(self.manifest["episodes"].values(), key=lambda e: e["from_index"])
        self._starts = [e["from_index"] for e in entries]
        self._entries = entries
        self._loaded: OrderedDict[int, dict[str, np.ndarray]] = OrderedDict()
        self.max_episodes = max_episodes
        self.max_bytes = max_bytes
        self._loaded_bytes = 0
        self._verified: set[int] = set()  # episodes whose file matched its manifest checksum
        self.num_layers = len(self.manifest["identity"]["layers"])

    @property
    def identity(self) -> dict:
        return self.manifest["identity"]

    def _episode(self, entry: dict) -> dict[str, np.ndarray]:
        key = entry["episode_index"]
        if key in self._loaded:
            self._loaded.move_to_end(key)
            return self._loaded[key]
        path = self.cache_dir / entry["file"]
        if not path.exists():
            raise CacheError(f"Cache file {path} is missing; validate the cache (`saivla cache validate`).")
        blob = path.read_bytes()
        if key not in self._verified:  # once per file and process: ~1 ms for an episode's ~0.5 MB
            digest = hashlib.sha256(blob).hexdigest()
            if digest != entry["sha256"]:
                raise CacheError(
                    f"Cache file {path} has SHA-256 {digest[:16]}…, its manifest {entry['sha256'][:16]}…: it was "
                    "replaced or damaged after the build. Rerun `saivla cache build` with the build's arguments (it "
                    f"rebuilds every file that does not match the manifest); `saivla cache validate {self.cache_dir}` "
                    "lists every such file."
                )
            self._verified.add(key)
        try:
            with np.load(io.BytesIO(blob)) as data:
                arrays = {name: data[name] for name in data.files}
        except (OSError, ValueError, zipfile.BadZipFile, EOFError) as error:
            raise CacheError(f"Cache file {path} is unreadable ({type(error).__name__}: {error}).") from error
        self._loaded[key] = arrays
        self._loaded_bytes += sum(array.nbytes for array in arrays.values())
        while len(self._loaded) > 1 and (len(self._loaded) > self.max_episodes or self._loaded_bytes > self.max_bytes):
            _, evicted = self._loaded.popitem(last=False)
            self._loaded_bytes -= sum(array.nbytes for array in evicted.values())
        return arrays

    def locate(self, index: int, interval_frames: int | None = None) -> tuple[dict, int]:
        """(episode entry, call row) for global frame ``index``; ``interval_frames`` re-applies a policy cadence
        to an every-frame cache."""
        position = bisect.bisect_right(self._starts, int(index)) - 1
        if position < 0 or int(index) >= self._starts[position] + self._entries[position]["length"]:
            raise CacheError(f"Frame index {int(index)} is not in the cache of {self.manifest['dataset_id']}.")
        entry = self._entries[position]
        frame = int(index) - entry["from_index"]
        if interval_frames is not None:
            frame = (frame // interval_frames) * interval_frames
        row = bisect.bisect_right(entry["call_frames"], frame) - 1
        return entry, row

    def features(
        self,
        indices: torch.Tensor,
        variants: list[int] | None = None,
        interval_frames: int | None = None,
    ) -> tuple[list[torch.Tensor], torch.Tensor]:
        """Hidden states (one (B, T, d) float16 tensor per layer) and mask (B, T) for global frame ``indices``;
        ``variants[b]`` picks the prompt variant of sample b (default: 0, the canonical prompt)."""
        rows = []
        for b, index in enumerate(indices.tolist()):
            entry, row = self.locate(index, interval_frames)
            arrays = self._episode(entry)
            variant = 0 if variants is None else variants[b] % arrays["mask"].shape[1]
            mask = arrays["mask"][row, variant]
            length = int(mask.sum())
            rows.append(([arrays[f"layer_{i}"][row, variant, :length] for i in range(self.num_layers)], length))
        longest = max(length for _, length in rows)
        d = rows[0][0][0].shape[-1]
        states = [np.zeros((len(rows), longest, d), dtype=np.float16) for _ in range(self.num_layers)]
        mask = np.zeros((len(rows), longest), dtype=bool)
        for b, (layers, length) in enumerate(rows):
            for i, layer in enumerate(layers):
                states[i][b, :length] = layer
            mask[b, :length] = True
        return [torch.from_numpy(s) for s in states], torch.from_numpy(mask)

    def num_variants(self) -> int:
        return 1 + int(self.manifest["variants"]["count"])
