"""Stage A: run the frozen Cerebrum over a LeRobotDataset at the policy's cadence and cache its multi-layer hidden
states (paper §Feature Caching).

Per episode the Cerebrum is called at frames 0, N·K, 2N·K, … (one call every N chunks of K executed steps, as
online; ``every_frame`` for ablations) with the policy's prompt template and image preprocessing. Each call is
cached for the canonical prompt and ``variants`` augmented prompts (JSON field shuffle, synonyms; seeds recorded),
since prompt augmentation happens before the Cerebrum. Episodes can be split over processes or machines with
``num_shards`` / ``shard_index`` (merge with `merge_shards`); a restarted run skips finished episodes.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import logging
import random
from pathlib import Path

import numpy as np
import torch
from lerobot.utils.constants import OBS_STATE

from lerobot_saivla.cache.identity import cache_identity, version_hash
from lerobot_saivla.cache.store import (
    CACHE_FORMAT_VERSION,
    MANIFEST,
    CacheError,
    now_iso,
    read_manifest,
    sha256_file,
    shard_manifest_name,
    write_episode,
    write_manifest,
)
from lerobot_saivla.calibration import calibrate_from_meta, forget_other_datasets_calibration
from lerobot_saivla.cerebrum.model import FrozenCerebrum
from lerobot_saivla.cerebrum.prompts import prompt_fields_for
from lerobot_saivla.robot.camera import roi_confidence
from lerobot_saivla.roi import make_roi_step
from lerobot_saivla.utils.dataset import dataset_fingerprint, fingerprint_differences, load_saivla_meta
from lerobot_saivla.utils.locks import exclusive_writer

logger = logging.getLogger(__name__)

DEPENDENCIES = ("lerobot_policy_saivla", "lerobot", "torch", "transformers", "numpy")


def dependency_versions() -> dict[str, str | None]:
    versions = {}
    for name in DEPENDENCIES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def variant_seed(prompt_seed: int, episode: int, frame: int, variant: int) -> int:
    """Process-independent seed of one augmented prompt."""
    digest = hashlib.sha256(f"{prompt_seed}:{episode}:{frame}:{variant}".encode()).digest()
    return int.from_bytes(digest[:7], "little")


def resolve_cerebrum_image_keys(config, camera_keys: list[str]) -> list[str]:
    keys = list(config.cerebrum_image_keys or camera_keys[:1])
    unknown = [k for k in keys if k not in camera_keys]
    if not keys or unknown:
        raise CacheError(f"Cerebrum cameras {keys} are not all in the dataset's cameras {camera_keys}.")
    return keys


def build_cache(
    config,
    dataset_root: str | Path | None,
    output: str | Path,
    *,
    repo_id: str | None = None,
    every_frame: bool = False,
    variants: int = 2,
    batch_size: int = 8,
    num_shards: int = 1,
    shard_index: int = 0,
    device: str = "cpu",
    progress: bool = True,
) -> dict:
    """Build (or resume) the cache of a LeRobotDataset for the Cerebrum of ``config`` (a `SaiVLAConfig`) in
    ``output``; returns the (shard) manifest. ``dataset_root`` is a local dataset folder; None loads ``repo_id``
    from the Hugging Face Hub (or its local cache). One writer per manifest: a second build of the same cache (or
    shard) while one runs is refused (`utils.locks.exclusive_writer`); shards of one cache build side by side."""
    manifest_name = MANIFEST if num_shards == 1 else shard_manifest_name(shard_index, num_shards)
    with exclusive_writer(Path(output) / manifest_name, "saivla cache build"):
        return _build_cache(config, dataset_root, output, repo_id=repo_id, every_frame=every_frame,
                            variants=variants, batch_size=batch_size, num_shards=num_shards,
                            shard_index=shard_index, device=device, progress=progress)  # fmt: skip


def _build_cache(
    config, dataset_root, output, *, repo_id, every_frame, variants, batch_size, num_shards, shard_index, device,
    progress,
) -> dict:  # fmt: skip
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from tqdm import tqdm

    if not 0 <= shard_index < num_shards:
        raise ValueError(f"shard_index must be in 0..{num_shards - 1}, got {shard_index}.")
    if variants < 0 or batch_size < 1:
        raise ValueError(f"variants must be ≥ 0 and batch_size ≥ 1, got {variants} and {batch_size}.")
    output = Path(output)
    if dataset_root is None and repo_id is None:
        raise ValueError("Give the dataset as a local folder (dataset_root) or a Hub repo id (repo_id).")
    if dataset_root is not None and not (Path(dataset_root) / "meta" / "info.json").is_file():
        raise FileNotFoundError(  # LeRobot would look for it on the Hub and report an offline or network error
            f"--dataset-root {dataset_root} is not a LeRobotDataset folder (no meta/info.json there). Give the folder "
            "`saivla generate` / `lerobot-record` wrote, or --repo-id alone for a Hub dataset."
        )
    repo_id = repo_id or f"local/{Path(dataset_root).name}"
    dataset = LeRobotDataset(repo_id, root=dataset_root)
    dataset_root = Path(dataset.root)
    fingerprint = dataset_fingerprint(dataset.meta)
    forget_other_datasets_calibration(config, dataset.meta, fingerprint)  # a checkpoint's config, fine-tuned here
    calibrate_from_meta(config, dataset_root, dataset.meta.camera_keys[0])  # as the policy's calibration does
    image_keys = resolve_cerebrum_image_keys(config, list(dataset.meta.camera_keys))
    identity = cache_identity(config, image_keys, every_frame=every_frame)
    interval = identity["cadence"]["interval_frames"]

    manifest_path = output / (MANIFEST if num_shards == 1 else shard_manifest_name(shard_index, num_shards))
    episodes_meta = dataset.meta.episodes
    manifest = read_manifest(manifest_path) if manifest_path.exists() else None
    if manifest is not None and manifest.get("version_hash") != version_hash(identity):
        raise CacheError(
            f"{manifest_path} was built for another Cerebrum configuration (version hash "
            f"{manifest.get('version_hash', '?')[:12]} ≠ {version_hash(identity)[:12]}); use a new --output."
        )
    saivla_meta = load_saivla_meta(dataset_root) or {}  # calibrate_from_meta warned if a sim copy lost it
    main_key = dataset.meta.camera_keys[0]
    roi_step = make_roi_step(config, main_key) if tuple(dataset.meta.features[OBS_STATE]["shape"]) == (16,) else None
    if manifest is None:
        manifest = {
            "format_version": CACHE_FORMAT_VERSION,
            "version_hash": version_hash(identity),
            "identity": identity,
            "dataset_id": repo_id,
            "dataset_fingerprint": fingerprint,
            "task_id": sorted(set(dataset.meta.tasks.index)),
            "big_brain_id": identity["big_brain_id"],
            "tokenizer_id": identity["tokenizer_id"],
            "prompt_id": identity["prompt_id"],
            "prompt_hash": identity["prompt_hash"],
            "prompt_table": config.prompt_fields,
            "layers": identity["layers"],
            "Nc": int(config.pons_num_context_tokens),
            "d": identity["d"],
            "K_chunk": int(config.chunk_size),
            "N": int(config.cerebrum_interval),
            "variants": {
                "count": variants,
                "shuffle_prob": config.prompt_shuffle_prob,
                "synonym_prob": config.prompt_synonym_prob,
                "seed": config.prompt_seed,
            },
            "camera_calib": saivla_meta.get("camera_calibration"),
            "roi_meta": roi_step.roi_meta() if roi_step is not None else None,
            "timestamp": now_iso(),
            "dependencies": dependency_versions(),
            "complete": False,
            "episodes": {},
        }
        if num_shards > 1:
            manifest["shard"] = {"index": shard_index, "count": num_shards}
    elif differences := fingerprint_differences(manifest.get("dataset_fingerprint"), fingerprint):
        raise CacheError(
            f"{manifest_path} was built on another version of the dataset {dataset_root} ("
            + "; ".join(differences)
            + "); build into a new --output."
        )

    mine = [e for e in range(fingerprint["total_episodes"]) if e % num_shards == shard_index]
    todo = [e for e in mine if not _finished(output, manifest, e)]
    if len(todo) < len(mine):
        logger.info("Resuming: %d of %d episodes already cached.", len(mine) - len(todo), len(mine))
    cerebrum = None
    if todo:
        cerebrum = FrozenCerebrum.from_policy_config(config).to(device)
        if list(cerebrum.layer_indices) != identity["layers"]:
            raise CacheError(
                f"Resolved layers {cerebrum.layer_indices} differ from the identity's {identity['layers']}."
            )
    builder = cerebrum.prompt_builder if cerebrum is not None else None
    bar = tqdm(todo, desc=f"Stage A cache (shard {shard_index + 1}/{num_shards})", unit="ep", disable=not progress)
    for episode in bar:
        start = int(episodes_meta["dataset_from_index"][episode])
        length = int(episodes_meta["length"][episode])
        call_frames = list(range(0, length, interval))
        items = []  # (call row, variant, frame, seed, prompt)
        samples = []
        for row, frame in enumerate(call_frames):
            sample = dataset[start + frame]
            samples.append(sample)
            fields = prompt_fields_for(sample["task"], config.prompt_fields)
            views = torch.stack([sample[key] for key in image_keys])  # (V_c, 3, H, W)
            items.append((row, 0, views, -1, builder.render(fields, training=False)))
            for v in range(1, variants + 1):
                seed = variant_seed(config.prompt_seed, episode, frame, v)
                items.append((row, v, views, seed, builder.render(fields, training=True, rng=random.Random(seed))))
        tokens = {}  # (row, variant) -> per-layer (T, d) arrays
        for first in range(0, len(items), batch_size):
            batch = items[first : first + batch_size]
            features = cerebrum(
                torch.stack([item[2] for item in batch]), ["" for _ in batch], prompts=[item[4] for item in batch]
            )
            mask = features.attention_mask.cpu()
            for b, (row, v, *_rest) in enumerate(batch):
                tokens[(row, v)] = [layer[b][mask[b]].cpu().numpy() for layer in features.hidden_states]
        longest = max(t[0].shape[0] for t in tokens.values())
        n_calls, n_variants = len(call_frames), variants + 1
        arrays = {
            f"layer_{i}": np.zeros((n_calls, n_variants, longest, identity["d"]), dtype=np.float16)
            for i in range(len(identity["layers"]))
        }
        arrays["mask"] = np.zeros((n_calls, n_variants, longest), dtype=bool)
        arrays["call_frames"] = np.asarray(call_frames, dtype=np.int64)
        arrays["variant_seeds"] = np.full((n_calls, n_variants), -1, dtype=np.int64)
        if roi_step is not None:  # the wrist-ROI boxes and geometric confidences at the call frames (roi_meta)
            states = np.stack([samples[row][OBS_STATE].numpy() for row in range(n_calls)])
            geometry = roi_step.geometry(states, *samples[0][main_key].shape[-2:])
            arrays["roi_boxes"] = geometry.boxes.astype(np.float32)  # (n_calls, 2, 4) u, v, half w, half h (px)
            arrays["roi_confidence"] = roi_confidence(geometry).astype(np.float32)  # (n_calls, 2)
        for row, v, _views, seed, _prompt in items:
            layers = tokens[(row, v)]
            for i, layer in enumerate(layers):
                arrays[f"layer_{i}"][row, v, : layer.shape[0]] = layer
            arrays["mask"][row, v, : layers[0].shape[0]] = True
            arrays["variant_seeds"][row, v] = seed
        relative, digest = write_episode(output, episode, arrays)
        manifest["episodes"][str(episode)] = {
            "episode_index": episode,
            "file": relative,
            "sha256": digest,
            "from_index": start,
            "length": length,
            "call_frames": call_frames,
            "tokens": [int(tokens[(row, 0)][0].shape[0]) for row in range(n_calls)],
            "task": dataset[start]["task"],
            "timestamp": now_iso(),
        }
        write_manifest(manifest_path, manifest)  # progress survives a kill
    manifest["complete"] = all(str(e) in manifest["episodes"] for e in mine)
    write_manifest(manifest_path, manifest)
    return manifest


def _finished(output: Path, manifest: dict, episode: int) -> bool:
    entry = manifest["episodes"].get(str(episode))
    if entry is None:
        return False
    path = output / entry["file"]
    return path.exists() and sha256_file(path) == entry["sha256"]
