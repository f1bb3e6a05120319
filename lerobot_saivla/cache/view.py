"""A look at random cached samples: per-layer token norms and a 2-D PCA of the tokens, as one PNG."""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np

from lerobot_saivla.cache.store import MANIFEST, read_manifest
from lerobot_saivla.utils.io import atomic_savefig


def view_cache(cache_dir: str | Path, output: str | Path, samples: int = 4, seed: int = 0) -> Path:
    """Plot ``samples`` random Cerebrum calls (canonical prompt) of the cache into ``output`` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cache_dir, output = Path(cache_dir), Path(output)
    manifest = read_manifest(cache_dir / MANIFEST)
    rng = random.Random(seed)
    entries = list(manifest["episodes"].values())
    picks = [(entry, rng.randrange(len(entry["call_frames"]))) for entry in rng.choices(entries, k=samples)]
    layers = manifest["identity"]["layers"]
    figure, axes = plt.subplots(2, samples, figsize=(4 * samples, 7), squeeze=False)
    for column, (entry, row) in enumerate(picks):
        with np.load(cache_dir / entry["file"]) as data:
            mask = data["mask"][row, 0]
            states = [data[f"layer_{i}"][row, 0][mask].astype(np.float32) for i in range(len(layers))]
        title = f"episode {entry['episode_index']}, frame {entry['call_frames'][row]}"
        for i, tokens in enumerate(states):
            axes[0, column].plot(np.linalg.norm(tokens, axis=1), label=f"layer {layers[i]}", linewidth=0.8)
        axes[0, column].set(title=title, xlabel="token", ylabel="L2 norm")
        axes[0, column].legend(fontsize=7)
        stacked = np.concatenate(states)
        centred = stacked - stacked.mean(axis=0)
        _, _, components = np.linalg.svd(centred, full_matrices=False)
        projected = centred @ components[:2].T
        start = 0
        for i, tokens in enumerate(states):
            part = projected[start : start + len(tokens)]
            axes[1, column].scatter(part[:, 0], part[:, 1], s=4, label=f"layer {layers[i]}")
            start += len(tokens)
        axes[1, column].set(title="PCA of tokens", xlabel="PC 1", ylabel="PC 2")
    figure.suptitle(f"{manifest['big_brain_id']} features of {manifest['dataset_id']} ({manifest['prompt_id']})")
    figure.tight_layout()
    atomic_savefig(figure, output, dpi=80)
    plt.close(figure)
    return output
