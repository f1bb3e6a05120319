"""Input checks shared by the tokenizer, the executor and the policy: errors name the argument, the expected
shape and what was received."""

from __future__ import annotations

import torch
from torch import Tensor


def check_shape(name: str, value: object, expected: str, shape: tuple[int | None, ...], fix: str) -> Tensor:
    """Check that `value` is a tensor whose shape matches `shape` (None entries are free)."""
    if not isinstance(value, Tensor):
        raise TypeError(f"`{name}` must be a torch.Tensor of shape {expected}; got {type(value).__name__}. {fix}")
    if value.ndim != len(shape) or any(s is not None and s != v for s, v in zip(shape, value.shape, strict=True)):
        raise ValueError(f"`{name}` must have shape {expected}; got shape {tuple(value.shape)}. {fix}")
    return value


def check_finite(name: str, value: Tensor, fix: str = "") -> None:
    """Reject NaN / inf, saying how many entries are bad."""
    finite = torch.isfinite(value)
    if not bool(finite.all()):
        raise ValueError(
            f"`{name}` must be finite; got {int((~finite).sum())} NaN/inf entries in a tensor of shape "
            f"{tuple(value.shape)}. {fix}".rstrip()
        )
