"""Backward-compatibility artifact of the `saivla` policy: loss, gradient statistics and actions under a fixed seed.

A change that alters what a trained checkpoint computes shows up as a mismatch in tests/test_backward_compat.py.
When the change is intended, regenerate the artifact and say why in the commit:

    python -m tests.artifacts.make_backward_compat
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import torch

ARTIFACT = Path(__file__).parent / "saivla_backward_compat.safetensors"


def compute_outputs() -> dict[str, torch.Tensor]:
    """Build the tiny policy from a fixed dataset and seed; one forward/backward and one chunk of actions."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    from lerobot_saivla import SaiVLAConfig
    from tests.tiny_dataset import make_tiny_dataset
    from tests.tiny_models import TINY_POLICY_OVERRIDES

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "dataset"
        make_tiny_dataset(root, num_episodes=2, episode_length=16, seed=0)
        dataset = LeRobotDataset(
            "local/saivla_tiny", root=root, delta_timestamps={"action": [i / 10 for i in range(4)]}
        )
        torch.manual_seed(0)
        policy = make_policy(SaiVLAConfig(**TINY_POLICY_OVERRIDES), ds_meta=dataset.meta)
        preprocessor, _ = make_pre_post_processors(policy.config, dataset_stats=dataset.meta.stats)
        frames = [dataset[i] for i in (0, 7, 20)]
        batch = {k: torch.stack([f[k] for f in frames]) for k in frames[0] if isinstance(frames[0][k], torch.Tensor)}
        batch["task"] = [f["task"] for f in frames]
        batch = preprocessor(batch)

    policy.train()
    loss, _ = policy.forward(batch)
    loss.backward()
    outputs = {"loss": loss.detach()}
    for name in ("pons", "cerebellum"):
        grads = torch.cat([p.grad.flatten() for p in getattr(policy, name).parameters() if p.grad is not None])
        outputs[f"{name}_grad_norm"] = grads.norm()
        outputs[f"{name}_grad_mean"] = grads.mean()
    policy.eval()
    policy.reset()
    observation = {k: v for k, v in batch.items() if k not in ("action", "action_is_pad")}
    outputs["actions"] = torch.stack([policy.select_action(observation) for _ in range(6)], dim=1)  # (B, 6, D)
    outputs["chunk"] = policy.predict_action_chunk(observation)  # (B, K, D)
    with torch.no_grad():  # the untrained policy mostly holds (high entropy), so also pin the raw logits
        outputs["logits"] = policy.chunk_logits(observation, policy.context_tokens(observation))  # (B, K, D, 3)
    return {k: v.detach().float().contiguous() for k, v in outputs.items()}


def main() -> None:
    from safetensors.torch import save_file

    save_file(compute_outputs(), str(ARTIFACT))
    print(f"Wrote {ARTIFACT}")


if __name__ == "__main__":
    main()
