"""The timing protocol's alternative heads on the Cerebellum trunk: the prefix cache is exact."""

import pytest
import torch

from lerobot_saivla.cerebellum import Cerebellum
from lerobot_saivla.eval.heads import IterativeActionHead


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


def test_per_step_queries_decode_k_by_d_by_3_logits_from_k_tokens():
    torch.manual_seed(0)
    per_step = Cerebellum(action_dim=3, chunk_size=4, state_dim=3, num_views=1, dim_model=32, n_heads=2, n_layers=2,
                          dim_feedforward=64, dropout=0.0, image_size=(32, 32), patch_size=16, vision_dim=16,
                          vision_layers=1, vision_heads=2, text_dim=0, query_layout="per_step")  # fmt: skip
    paper = _trunk()
    decoded = {}  # the action tokens the blocks decode: the final norm's input

    def record(name):
        def hook(module, args, output):
            decoded[name] = tuple(args[0].shape)

        return hook

    for name, model in (("per_step", per_step), ("per_dimension", paper)):
        model.norm.register_forward_hook(record(name))
    context, views, state = torch.randn(2, 4, 32), torch.rand(2, 1, 3, 32, 32), torch.randn(2, 3)
    logits = per_step(context, views, state=state)
    assert logits.shape == paper(context, views, state=state).shape == (2, 4, 3, 3) and logits.dtype == torch.float32
    assert decoded == {"per_step": (2, 4, 32), "per_dimension": (2, 12, 32)}  # K vs K·D action tokens
    assert per_step.action_queries.shape == (4, 32) and paper.action_queries.shape == (4, 3, 32)
    logits.sum().backward()
    assert per_step.action_queries.grad.abs().sum() > 0 and per_step.head.proj.weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="query_layout must be 'per_dimension' or 'per_step'"):
        Cerebellum(action_dim=3, chunk_size=4, state_dim=3, num_views=1, dim_model=32, n_heads=2, n_layers=1,
                   dim_feedforward=64, dropout=0.0, image_size=(32, 32), patch_size=16, vision_dim=16,
                   vision_layers=1, vision_heads=2, text_dim=0, query_layout="per_token")  # fmt: skip
