"""The timing protocol's alternative heads on the Cerebellum trunk: the prefix cache is exact."""

import pytest
import torch

from lerobot_saivla.cerebellum import Cerebellum
from lerobot_saivla.eval.heads import IterativeActionHead, PerStepParaCAT


def _trunk() -> Cerebellum:
    torch.manual_seed(0)
    return Cerebellum(action_dim=3, chunk_size=4, state_dim=3, num_views=1, dim_model=32, n_heads=2, n_layers=2,
                      dim_feedforward=64, dropout=0.0, image_size=(32, 32), patch_size=16, vision_dim=16,
                      vision_layers=1, vision_heads=2, text_dim=0).eval()  # fmt: skip


@pytest.mark.parametrize("kind", ["flow", "ddim"])
def test_prefix_cached_steps_equal_the_naive_whole_trunk_steps(kind):
    trunk = _trunk()
    head = IterativeActionHead(trunk, kind, steps=3).eval()
    context, views, state = torch.randn(2, 4, 32), torch.rand(2, 1, 3, 32, 32), torch.randn(2, 3)
    parts = trunk.observation_prefix(context, views, None, state)
    noisy, t = torch.randn(2, 4, 3), torch.tensor([0.3, 0.9])
    with torch.no_grad():
        naive = head.predict(parts, noisy, t)
        cached = head.predict(parts, noisy, t, head.encode_prefix(parts))
    torch.testing.assert_close(cached, naive, atol=1e-5, rtol=1e-5)
    a = head.sample(context, views, state=state, cached=True, generator=torch.Generator().manual_seed(1))
    b = head.sample(context, views, state=state, cached=False, generator=torch.Generator().manual_seed(1))
    assert a.shape == (2, 4, 3)
    torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)
    loss = head.training_loss(context, views, torch.randn(2, 4, 3), state=state)
    assert loss.ndim == 0 and torch.isfinite(loss)


def test_per_step_paracat_emits_k_by_d_by_3_logits_from_k_tokens():
    trunk = _trunk()
    logits = PerStepParaCAT(trunk)(torch.randn(2, 4, 32), torch.rand(2, 1, 3, 32, 32), state=torch.randn(2, 3))
    assert logits.shape == (2, 4, 3, 3) == trunk(torch.randn(2, 4, 32), torch.rand(2, 1, 3, 32, 32),
                                                 state=torch.randn(2, 3)).shape  # fmt: skip
