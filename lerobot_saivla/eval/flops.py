"""FLOPs measured with torch's flop counter (not estimated by hand).

The counter sees 0 FLOPs inside fused attention kernels, so counting runs with scaled-dot-product attention forced
onto its math path and with `nn.MultiheadAttention`'s inference fast path off, where every matmul is visible."""

from __future__ import annotations

from collections.abc import Callable

import torch


def count_flops(function: Callable, *args, **kwargs) -> tuple[int, object]:
    """(total FLOPs, result) of one call of ``function`` under `torch.utils.flop_counter.FlopCounterMode`."""
    from torch.nn.attention import SDPBackend, sdpa_kernel
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    fastpath = torch.backends.mha.get_fastpath_enabled()
    torch.backends.mha.set_fastpath_enabled(False)
    try:
        with torch.no_grad(), sdpa_kernel(SDPBackend.MATH), counter:
            result = function(*args, **kwargs)
    finally:
        torch.backends.mha.set_fastpath_enabled(fastpath)
    return int(counter.get_total_flops()), result
