"""Pons adapter: compiles the frozen Cerebrum's multi-layer states into Nc context tokens (paper §Pons Adapter).

    H̃^(l) = H_B^(l) W_l + b_l                 layer-wise projections to the shared width d
    G = Fuse([H̃^(l1); H̃^(lm); H̃^(lL)])       GLU gate + cross-layer attention over the concatenated layers
    A = softmax(Q (G W_k)^T / sqrt(d))         attention pooling with Nc learnable queries Q
    C = LN(A G W_v)                            (B, Nc, d)

The paper names "GLU and cross-layer attention" without giving their wiring. Ours: each layer's tokens get a
learnable layer embedding, a GLU feed-forward gates every token, then one self-attention block runs over the
tokens of all layers together, so a token of the late layer can attend to early-layer tokens at any position.
Padding tokens (the Cerebrum right-pads prompts of different length) are masked everywhere.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn


class PonsGLU(nn.Module):
    """Pre-norm gated linear unit feed-forward with a residual: x + W_o (a ⊙ σ(b)), [a; b] = W_i LN(x)."""

    def __init__(self, dim: int, hidden: int, dropout: float) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.inner = nn.Linear(dim, 2 * hidden)
        self.outer = nn.Linear(hidden, dim)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: Tensor) -> Tensor:
        value, gate = self.inner(self.norm(x)).chunk(2, dim=-1)  # (B, T, hidden) each
        return x + self.dropout(self.outer(value * torch.sigmoid(gate)))


class PonsAdapter(nn.Module):
    """Layer-wise projection → GLU + cross-layer attention fusion → attention pooling → LayerNorm.

    Args:
        layer_dims: width d_l of each Cerebrum layer that is fed in (in order).
        dim_model: d, the width of the context tokens (the Cerebellum's width).
        num_context_tokens: Nc (paper: 24).
        n_heads: heads of the cross-layer attention.
        dropout: dropout in the GLU feed-forward (residual path).
        attention_dropout: dropout on the cross-layer attention weights. 0 (default) keeps PyTorch's fused attention
            kernel; with dropout on the weights CPU attention falls back to the math path (the CPU preset's Pons
            forward took ~2x as long with 0.1, a whole training step ~4 % longer).
    """

    def __init__(
        self,
        layer_dims: Sequence[int],
        dim_model: int,
        num_context_tokens: int = 24,
        n_heads: int = 8,
        dropout: float = 0.0,
        attention_dropout: float = 0.0,
    ) -> None:
        super().__init__()
        if not layer_dims:
            raise ValueError("The Pons adapter needs at least one Cerebrum layer width, got none.")
        self.layer_dims = tuple(int(d) for d in layer_dims)
        self.dim_model = dim_model
        self.layer_projections = nn.ModuleList(nn.Linear(d_l, dim_model) for d_l in self.layer_dims)
        self.layer_embeddings = nn.Parameter(torch.zeros(len(self.layer_dims), dim_model))
        self.glu = PonsGLU(dim_model, 2 * dim_model, dropout)
        self.fusion_norm = nn.LayerNorm(dim_model)
        self.cross_layer_attention = nn.MultiheadAttention(
            dim_model, n_heads, dropout=attention_dropout, batch_first=True
        )
        self.queries = nn.Parameter(torch.randn(num_context_tokens, dim_model) / math.sqrt(dim_model))
        self.key_projection = nn.Linear(dim_model, dim_model)  # W_k
        self.value_projection = nn.Linear(dim_model, dim_model)  # W_v
        self.output_norm = nn.LayerNorm(dim_model)

    @property
    def num_context_tokens(self) -> int:
        return self.queries.shape[0]

    def forward(self, hidden_states: Sequence[Tensor], attention_mask: Tensor) -> Tensor:
        """Args:
            hidden_states: one (B, T_B, d_l) tensor per Cerebrum layer (any float dtype; float16 from the cache).
            attention_mask: (B, T_B) bool, True on real tokens (shared by all layers of one Cerebrum call).

        Returns:
            C: (B, Nc, d) context tokens.
        """
        if len(hidden_states) != len(self.layer_projections):
            raise ValueError(
                f"The Pons adapter was built for {len(self.layer_projections)} Cerebrum layers "
                f"(widths {list(self.layer_dims)}), got {len(hidden_states)} tensors."
            )
        dtype = self.queries.dtype
        projected = []
        for index, (states, projection) in enumerate(zip(hidden_states, self.layer_projections, strict=True)):
            if states.ndim != 3 or states.shape[-1] != self.layer_dims[index]:
                raise ValueError(
                    f"Cerebrum layer {index} must be (B, T, {self.layer_dims[index]}), got {tuple(states.shape)}."
                )
            projected.append(projection(states.to(dtype)) + self.layer_embeddings[index])  # (B, T_B, d)
        tokens = torch.cat(projected, dim=1)  # (B, T, d), T = n_layers * T_B
        mask = attention_mask.bool().repeat(1, len(projected))  # (B, T)
        padding = ~mask

        tokens = self.glu(tokens)
        normed = self.fusion_norm(tokens)
        fused, _ = self.cross_layer_attention(normed, normed, normed, key_padding_mask=padding, need_weights=False)
        tokens = tokens + fused  # G: (B, T, d)

        keys = self.key_projection(tokens)  # K_a = G W_k: (B, T, d)
        values = self.value_projection(tokens)  # V_a = G W_v: (B, T, d)
        scores = torch.einsum("nd,btd->bnt", self.queries, keys) / math.sqrt(self.dim_model)  # (B, Nc, T)
        scores = scores.masked_fill(padding[:, None, :], torch.finfo(scores.dtype).min)
        pooled = torch.softmax(scores, dim=-1) @ values  # A V_a: (B, Nc, d)
        return self.output_norm(pooled)
