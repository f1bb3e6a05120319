"""Run the Cerebrum once on one image and instruction, and summarise its per-layer features.

This is the offline smoke run behind ``saivla cerebrum``: it shows what the Stage-A cache will store for one
Cerebrum call (one tensor (1, T, d) per selected layer).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from lerobot_saivla.cerebrum.model import CerebrumFeatures, FrozenCerebrum


def synthetic_tabletop_image(height: int = 256, width: int = 256, seed: int = 0) -> torch.Tensor:
    """A deterministic tabletop picture (table, pot, cube), (3, H, W) float in [0, 1], for runs without a camera."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:height, 0:width] / np.array([height, width])[:, None, None]
    image = np.empty((height, width, 3), dtype=np.float32)
    image[:] = (0.55, 0.65, 0.80)  # wall
    table = yy > 0.45
    image[table] = (0.55, 0.40, 0.25)  # wooden table
    pot = ((xx - 0.65) / 0.16) ** 2 + ((yy - 0.65) / 0.10) ** 2 < 1.0
    image[pot] = (0.20, 0.20, 0.22)  # pot rim
    cube_x, cube_y = 0.25 + 0.1 * rng.random(), 0.60 + 0.05 * rng.random()
    cube = (np.abs(xx - cube_x) < 0.05) & (np.abs(yy - cube_y) < 0.05)
    image[cube] = (0.85, 0.10, 0.10)  # red cube
    image += rng.normal(0.0, 0.01, image.shape).astype(np.float32)  # sensor noise
    return torch.from_numpy(image.clip(0.0, 1.0)).permute(2, 0, 1).contiguous()


def load_image(path: str | Path) -> torch.Tensor:
    """Read an RGB image file as (3, H, W) float in [0, 1]."""
    from PIL import Image

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Image file {str(path)!r} does not exist; pass an existing PNG/JPEG or omit --image.")
    with Image.open(path) as image:
        array = np.asarray(image.convert("RGB"), dtype=np.float32) / 255.0
    return torch.from_numpy(array).permute(2, 0, 1).contiguous()


def describe_features(cerebrum: FrozenCerebrum, features: CerebrumFeatures) -> list[dict[str, object]]:
    """One row per exposed layer: its role, index, shape, dtype and mean token norm over real tokens."""
    roles = _layer_roles(len(features.layer_indices))
    mask = features.attention_mask  # (B, T)
    rows = []
    for role, index, states in zip(roles, features.layer_indices, features.hidden_states, strict=True):
        norms = states.float().norm(dim=-1)[mask]  # (real tokens,)
        rows.append(
            {
                "role": role,
                "layer": index,
                "of_layers": cerebrum.num_layers,
                "shape": tuple(states.shape),
                "dtype": str(states.dtype).removeprefix("torch."),
                "mean_token_norm": float(norms.mean()),
            }
        )
    return rows


def _layer_roles(count: int) -> list[str]:
    if count == 3:
        return ["early", "mid", "late"]
    return [f"layer {i + 1}/{count}" for i in range(count)]
