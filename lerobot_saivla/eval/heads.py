"""Action heads on the same Cerebellum trunk, for the timing protocol (paper §Complexity and Latency, Appendix
"Timing Protocol"): the same ViT, projections, observation prefix and transformer blocks, with different action
tokens and decoders.

- ParaCAT (ours): K·D query tokens, one forward, ternary logits (`Cerebellum.forward`).
- ParaCAT per-step: K query tokens each emitting D×3 logits (`Cerebellum(query_layout="per_step")`, the
  policy's ``action_query_layout`` option).
- Flow matching (pi0-style): K noisy-action tokens, 10 Euler steps of the velocity field.
- Diffusion (DDIM, epsilon prediction): K noisy-action tokens, 10 deterministic DDIM steps.

The iterative heads run either naively (the whole trunk, prefix included, at every step) or with the usual
speed-up: the observation prefix is encoded once and its per-layer keys / values cached, and only the action
tokens are re-run at each step (block-causal attention, as pi0 does: the prefix never attends to action tokens,
which is what makes the cache exact). Weights are untrained: these heads exist to be timed and FLOP-counted under
matched conditions, not to act.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lerobot_saivla.cerebellum import (
    Cerebellum,
    CerebellumBlock,
    _rotate_half,
    additive_padding_mask,
    rotary_tables,
)


def _attend(block: CerebellumBlock, x: Tensor, rotary, key_padding: Tensor | None, prefix_kv=None, causal_prefix=0):
    """One block over tokens ``x``; ``prefix_kv`` = cached (k, v, key_padding) of earlier tokens they attend to.
    ``causal_prefix`` > 0: the first ``causal_prefix`` tokens of ``x`` do not attend to the rest. Returns the new x
    and this call's (k, v)."""
    batch, tokens, dim = x.shape
    q, k, v = block.qkv(block.attention_norm(x)).view(batch, tokens, 3, block.n_heads, -1).permute(2, 0, 3, 1, 4)
    cos, sin = rotary
    q, k = q * cos + _rotate_half(q) * sin, k * cos + _rotate_half(k) * sin
    keys, values, padding = k, v, key_padding
    if prefix_kv is not None:
        keys, values = torch.cat([prefix_kv[0], k], dim=2), torch.cat([prefix_kv[1], v], dim=2)
        padding = torch.cat([prefix_kv[2], key_padding], dim=1)
    mask = additive_padding_mask(padding, q.dtype)  # (B, 1, 1, T_keys), as the ParaCAT path attends
    if causal_prefix:
        blocked = torch.zeros(tokens, keys.shape[2], dtype=torch.bool, device=x.device)
        blocked[:causal_prefix, causal_prefix:] = True  # prefix rows never see action columns
        mask = mask.masked_fill(blocked, -math.inf)
    attended = F.scaled_dot_product_attention(q, keys, values, attn_mask=mask)
    x = x + block.attention_out(attended.transpose(1, 2).reshape(batch, tokens, dim))
    return x + block.mlp(block.mlp_norm(x)), (k, v)


class IterativeActionHead(nn.Module):
    """Flow-matching or DDIM head over K action tokens on a `Cerebellum` trunk (its blocks are shared)."""

    def __init__(self, trunk: Cerebellum, kind: str, steps: int = 10) -> None:
        super().__init__()
        if kind not in ("flow", "ddim"):
            raise ValueError(f"kind must be 'flow' or 'ddim', got {kind!r}.")
        dim = trunk.action_queries.shape[-1]
        self.trunk, self.kind, self.steps = trunk, kind, steps
        self.action_in = nn.Linear(trunk.action_dim, dim)
        self.time_in = nn.Sequential(nn.Linear(dim, dim), nn.SiLU(), nn.Linear(dim, dim))
        self.action_out = nn.Linear(dim, trunk.action_dim)
        betas = torch.linspace(1e-4, 0.02, 1000)
        self.register_buffer("alphas_cumprod", torch.cumprod(1.0 - betas, dim=0))

    def _time_embedding(self, t: Tensor, dim: int) -> Tensor:
        half = dim // 2
        freqs = torch.exp(-math.log(10_000.0) * torch.arange(half, device=t.device) / half)
        angles = t[:, None] * freqs[None] * 1000.0
        return self.time_in(torch.cat([angles.sin(), angles.cos()], dim=-1))  # (B, d)

    def _action_tokens(self, noisy: Tensor, t: Tensor) -> Tensor:
        tokens = self.action_in(noisy) + self._time_embedding(t, self.action_in.out_features)[:, None]
        return tokens + self.trunk._modality("action")  # (B, K, d)

    def predict(self, prefix_parts, noisy: Tensor, t: Tensor, cache=None) -> Tensor:
        """The network output (velocity for flow, noise for DDIM) for K action tokens: (B, K, D)."""
        prefix, positions, mask = prefix_parts
        batch, chunk = noisy.shape[:2]
        head_dim = prefix.shape[-1] // self.trunk.n_heads
        steps = torch.arange(chunk, device=noisy.device)[None].expand(batch, -1)
        actions = self._action_tokens(noisy, t)
        action_mask = torch.ones(batch, chunk, dtype=torch.bool, device=noisy.device)
        if cache is None:  # naive: the whole trunk, prefix included, block-causal
            x = torch.cat([prefix, actions], dim=1)
            rotary = rotary_tables(torch.cat([positions, steps], dim=1), head_dim)
            padding = ~torch.cat([mask, action_mask], dim=1)
            for block in self.trunk.blocks:
                x, _ = _attend(block, x, rotary, padding, causal_prefix=prefix.shape[1])
            z = x[:, -chunk:]
        else:  # prefix keys / values cached: only the action tokens run
            rotary = rotary_tables(steps, head_dim)
            z = actions
            for block, layer_kv in zip(self.trunk.blocks, cache, strict=True):
                z, _ = _attend(block, z, rotary, ~action_mask, prefix_kv=layer_kv)
        return self.action_out(self.trunk.norm(z))

    def encode_prefix(self, prefix_parts) -> list[tuple[Tensor, Tensor, Tensor]]:
        """Run the observation prefix through the blocks once; per layer its (k, v, key padding)."""
        prefix, positions, mask = prefix_parts
        rotary = rotary_tables(positions, prefix.shape[-1] // self.trunk.n_heads)
        cache, x = [], prefix
        for block in self.trunk.blocks:
            x, (k, v) = _attend(block, x, rotary, ~mask)
            cache.append((k, v, ~mask))
        return cache

    @torch.no_grad()
    def sample(self, context, views, text=None, state=None, cached: bool = True, generator=None) -> Tensor:
        """(B, K, D) action chunk after `steps` integration / denoising steps."""
        parts = self.trunk.observation_prefix(context, views, text, state)
        batch = context.shape[0]
        cache = self.encode_prefix(parts) if cached else None
        x = torch.randn(batch, self.trunk.chunk_size, self.trunk.action_dim, generator=generator)
        if self.kind == "flow":  # Euler from t = 1 (noise) to t = 0 (data), x_t = t·noise + (1 - t)·action
            dt = 1.0 / self.steps
            for i in range(self.steps):
                t = torch.full((batch,), 1.0 - i * dt)
                x = x - dt * self.predict(parts, x, t, cache)
            return x
        timesteps = torch.linspace(999, 0, self.steps).long()
        for i, step in enumerate(timesteps):
            alpha = self.alphas_cumprod[step]
            alpha_next = self.alphas_cumprod[timesteps[i + 1]] if i + 1 < self.steps else torch.tensor(1.0)
            eps = self.predict(parts, x, torch.full((batch,), step / 1000.0), cache)
            x0 = (x - (1 - alpha).sqrt() * eps) / alpha.sqrt()
            x = alpha_next.sqrt() * x0 + (1 - alpha_next).sqrt() * eps  # DDIM, eta = 0
        return x

    def training_loss(self, context, views, actions: Tensor, text=None, state=None) -> Tensor:
        """One training step's loss: a single trunk pass at a random time (flow: velocity, DDIM: noise)."""
        parts = self.trunk.observation_prefix(context, views, text, state)
        batch = actions.shape[0]
        noise = torch.randn_like(actions)
        if self.kind == "flow":
            t = torch.rand(batch)
            noisy = t[:, None, None] * noise + (1 - t[:, None, None]) * actions
            return F.mse_loss(self.predict(parts, noisy, t), noise - actions)
        step = torch.randint(0, 1000, (batch,))
        alpha = self.alphas_cumprod[step][:, None, None]
        noisy = alpha.sqrt() * actions + (1 - alpha).sqrt() * noise
        return F.mse_loss(self.predict(parts, noisy, step / 1000.0), noise)
