"""Pons adapter and Cerebellum / ParaCAT on tiny sizes (paper §Pons Adapter, §Cerebellum)."""

import pytest
import torch

from lerobot_saivla.cerebellum import Cerebellum, CerebellumTextEncoder
from lerobot_saivla.pons import PonsAdapter


def _cerebellum(action_dim, num_views, state_dim=5, chunk=3, text_dim=8):
    torch.manual_seed(0)
    return Cerebellum(
        action_dim=action_dim, chunk_size=chunk, state_dim=state_dim, num_views=num_views, dim_model=16,
        n_heads=2, n_layers=2, dim_feedforward=32, dropout=0.0, image_size=(32, 32), patch_size=16,
        vision_dim=8, vision_layers=1, vision_heads=2, text_dim=text_dim,
    )  # fmt: skip


def test_pons_pools_multi_layer_states_into_nc_normalized_tokens():
    torch.manual_seed(0)
    pons = PonsAdapter([12, 12, 12], dim_model=16, num_context_tokens=5, n_heads=2)
    states = [torch.randn(2, 7, 12).half() for _ in range(3)]  # float16, as from the cache
    mask = torch.ones(2, 7, dtype=torch.bool)
    mask[1, 5:] = False
    context = pons(states, mask)
    assert context.shape == (2, 5, 16) and context.dtype == torch.float32
    assert torch.allclose(context.mean(-1), torch.zeros(2, 5), atol=1e-5)  # final LayerNorm
    # Padded tokens do not influence the context.
    perturbed = [s.clone() for s in states]
    for s in perturbed:
        s[1, 5:] = 100.0
    assert torch.allclose(pons(perturbed, mask)[1], context[1], atol=1e-5)
    assert not torch.allclose(pons(perturbed, mask)[0], context[0] + 1)
    with pytest.raises(ValueError, match="built for 3 Cerebrum layers"):
        pons(states[:2], mask)
    with pytest.raises(ValueError, match=r"must be \(B, T, 12\)"):
        pons([torch.randn(2, 7, 10)] * 3, mask)


@pytest.mark.parametrize(("action_dim", "num_views"), [(1, 1), (7, 1), (14, 2), (16, 3)])
def test_one_forward_gives_all_k_steps_of_logits(action_dim, num_views):
    cerebellum = _cerebellum(action_dim, num_views)
    context = torch.randn(2, 4, 16)
    views = torch.rand(2, num_views, 3, 48, 40)  # resized to 32x32 inside
    text = (torch.randn(2, 6, 8), torch.ones(2, 6, dtype=torch.bool))
    logits = cerebellum(context, views, text, torch.randn(2, 5))
    assert logits.shape == (2, 3, action_dim, 3)
    assert torch.isfinite(logits).all()


def test_cerebellum_uses_every_input():
    cerebellum = _cerebellum(4, 2)
    context, views = torch.randn(1, 4, 16), torch.rand(1, 2, 3, 32, 32)
    text, state = (torch.randn(1, 6, 8), torch.ones(1, 6, dtype=torch.bool)), torch.randn(1, 5)
    base = cerebellum(context, views, text, state)
    for changed in (
        cerebellum(
            context + torch.randn_like(context), views, text, state
        ),  # (a constant shift is LayerNorm-invariant)
        cerebellum(context, views.flip(-1), text, state),
        cerebellum(context, views, (text[0] + 1, text[1]), state),
        cerebellum(context, views, text, state + 1),
    ):
        assert not torch.allclose(changed, base)
    # Masked text tokens are ignored.
    masked = (text[0].clone(), text[1].clone())
    masked[1][0, 4:] = False
    moved = (masked[0].clone(), masked[1])
    moved[0][0, 4:] += 50.0
    assert torch.allclose(
        cerebellum(context, views, masked, state), cerebellum(context, views, moved, state), atol=1e-5
    )


def test_no_state_and_no_text_variants():
    cerebellum = _cerebellum(3, 1, state_dim=0, text_dim=0)
    assert cerebellum(torch.randn(2, 4, 16), torch.rand(2, 1, 3, 32, 32)).shape == (2, 3, 3, 3)
    with pytest.raises(ValueError, match="built for 1 views, got 2"):
        cerebellum(torch.randn(2, 4, 16), torch.rand(2, 2, 3, 32, 32))


def test_frozen_text_encoder_is_frozen_and_memoised():
    encoder = CerebellumTextEncoder("embedded:all-minilm-l6-v2", max_length=10)
    assert encoder.hidden_size == 384
    assert all(not p.requires_grad for p in encoder.encoder.parameters())
    encoder.train()
    assert not encoder.encoder.training
    tokens, mask = encoder(["put the cube into the pot", "fold the cloth", "put the cube into the pot"])
    assert tokens.shape == (3, 10, 384) and mask.shape == (3, 10)
    assert torch.equal(tokens[0], tokens[2]) and not torch.equal(tokens[0], tokens[1])
    assert mask[1].sum() < mask.shape[1]  # short instruction is padded
    assert len(encoder._memo) == 2


def test_rotary_positions_are_relative():
    """RoPE: the attention score of a query at position i and a key at position j depends on i - j only."""
    from lerobot_saivla.cerebellum import _rotate_half, rotary_tables

    torch.manual_seed(0)
    q, k = torch.randn(8), torch.randn(8)

    def score(i, j):
        cos, sin = rotary_tables(torch.tensor([[i, j]]), head_dim=8)  # (1, 1, 2, 8)
        rq = q * cos[0, 0, 0] + _rotate_half(q) * sin[0, 0, 0]
        rk = k * cos[0, 0, 1] + _rotate_half(k) * sin[0, 0, 1]
        return float(rq @ rk)

    assert score(3, 1) == pytest.approx(score(10, 8), abs=1e-5)
    assert score(3, 1) == pytest.approx(score(22, 20), abs=1e-5)
    assert score(3, 1) != pytest.approx(score(3, 2), abs=1e-3)


def test_action_queries_are_positioned_by_their_time_step():
    """The step index k is each action query's rotary position: the same query embedding placed at step 0 or at
    step 2 gives different logits."""
    cerebellum = _cerebellum(2, 1, chunk=3)
    context, views = torch.randn(1, 4, 16), torch.rand(1, 1, 3, 32, 32)
    base = cerebellum(context, views)
    with torch.no_grad():
        cerebellum.action_queries[[0, 2]] = cerebellum.action_queries[[2, 0]].clone()
    swapped = cerebellum(context, views)
    assert not torch.allclose(swapped[:, 0], base[:, 2], atol=1e-4)  # same query, different step position


def test_padded_keys_are_ignored_exactly_as_with_a_boolean_mask():
    """The additive float mask (fused CPU kernel) computes what the boolean key-padding mask does."""
    from lerobot_saivla.cerebellum import CerebellumBlock, additive_padding_mask

    torch.manual_seed(0)
    block = CerebellumBlock(dim=16, n_heads=2, dim_feedforward=32, dropout=0.0).eval()
    x = torch.randn(3, 7, 16)
    padding = torch.zeros(3, 7, dtype=torch.bool)
    padding[0, 5:] = padding[2, 1:3] = True
    q, k, v = block.qkv(block.attention_norm(x)).view(3, 7, 3, 2, -1).permute(2, 0, 3, 1, 4)
    reference = torch.nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=~padding[:, None, None, :])
    reference = x + block.attention_out(reference.transpose(1, 2).reshape(3, 7, 16))
    reference = reference + block.mlp(block.mlp_norm(reference))
    mask = additive_padding_mask(padding, x.dtype)
    torch.testing.assert_close(block(x, mask), reference)
    changed = x.clone()
    changed[0, 5:] += 10.0  # what padded tokens hold does not reach the others
    torch.testing.assert_close(block(changed, mask)[0, :5], block(x, mask)[0, :5])


def test_attention_dropout_is_its_own_setting_and_off_by_default():
    from lerobot_saivla import SaiVLAConfig
    from lerobot_saivla.cerebellum import CerebellumBlock

    assert SaiVLAConfig().attention_dropout == 0.0
    with pytest.raises(ValueError, match="attention_dropout"):
        SaiVLAConfig(attention_dropout=1.0)
    torch.manual_seed(0)
    x = torch.randn(2, 6, 16)
    quiet = CerebellumBlock(16, 2, 32, dropout=0.0).train()
    torch.testing.assert_close(quiet(x), quiet(x))  # no attention dropout: training forward is deterministic
    noisy = CerebellumBlock(16, 2, 32, dropout=0.0, attention_dropout=0.5).train()
    assert not torch.allclose(noisy(x), noisy(x))
    assert torch.allclose(noisy.eval()(x), noisy(x))  # off at inference


def test_pons_and_roi_fusion_take_attention_dropout_not_residual_dropout():
    """The Pons GLU and the Cerebellum keep `dropout` on their residual paths, but attention weights (Pons cross-layer
    attention, ROI fusion) are dropped only with `attention_dropout`: at 0 a training forward of the Pons is
    deterministic when its GLU dropout is off, so CPU attention keeps its fused kernel."""
    from lerobot_saivla.roi import ROIFusion

    torch.manual_seed(0)
    states, mask = [torch.randn(2, 7, 12) for _ in range(3)], torch.ones(2, 7, dtype=torch.bool)
    pons = PonsAdapter([12, 12, 12], dim_model=16, num_context_tokens=5, n_heads=2, dropout=0.5).train()
    assert pons.cross_layer_attention.dropout == 0.0 and pons.glu.dropout.p == 0.5
    quiet = PonsAdapter([12, 12, 12], dim_model=16, num_context_tokens=5, n_heads=2).train()
    torch.testing.assert_close(quiet(states, mask), quiet(states, mask))
    noisy = PonsAdapter([12, 12, 12], 16, 5, n_heads=2, attention_dropout=0.5).train()
    assert not torch.allclose(noisy(states, mask), noisy(states, mask))
    assert ROIFusion(16, 2, attention_dropout=0.3).attention.dropout == 0.3
    cerebellum = Cerebellum(
        action_dim=2, chunk_size=2, state_dim=0, num_views=1, dim_model=16, n_heads=2, n_layers=1,
        dim_feedforward=32, dropout=0.4, image_size=(32, 32), patch_size=8, vision_dim=8, vision_layers=1,
        vision_heads=2, text_dim=0, num_rois=2, attention_dropout=0.2,
    )  # fmt: skip
    assert cerebellum.roi_fusion.attention.dropout == 0.2


def test_wrist_rois_are_tokenized_on_their_own_patch_grid():
    """A 16² ROI gives (16/8)² = 4 tokens with the ViT's positions interpolated, not the 16 of a resized 32² view."""
    torch.manual_seed(0)
    cerebellum = Cerebellum(
        action_dim=2, chunk_size=2, state_dim=0, num_views=1, dim_model=16, n_heads=2, n_layers=1,
        dim_feedforward=32, dropout=0.0, image_size=(32, 32), patch_size=8, vision_dim=8, vision_layers=1,
        vision_heads=2, text_dim=0, num_rois=2,
    ).eval()  # fmt: skip
    context, views = torch.randn(1, 3, 16), torch.rand(1, 1, 3, 32, 32)
    rois, confidence = torch.rand(1, 2, 3, 16, 16), torch.ones(1, 2)
    tokens, _, _ = cerebellum.observation_prefix(context, views, rois=rois, roi_confidence=confidence)
    assert tokens.shape[1] == 3 + 16 + 2 * 4  # context + main-view patches + 2 ROIs × 4 patches
    vit = cerebellum.vit
    assert vit._position_embedding(vit.grid) is vit.position_embedding
    assert vit._position_embedding((2, 2)).shape == (1, 4, 8)
    with torch.no_grad():  # a table that is constant over the grid stays that constant on any grid
        vit.position_embedding.copy_(torch.arange(8.0).expand(1, 16, 8))
    torch.testing.assert_close(vit._position_embedding((2, 3)), torch.arange(8.0).expand(1, 6, 8))
    assert cerebellum(context, views, rois=rois, roi_confidence=confidence).shape == (1, 2, 2, 3)
    with pytest.raises(ValueError, match="multiples of the patch size"):
        vit(torch.rand(1, 3, 12, 12), resize=False)


def test_the_visual_probe_reads_only_the_visual_tokens_and_leaves_the_logits_alone():
    """`probe_dim`: an attention-pooling readout of the views' and ROIs' tokens (the auxiliary object-position
    loss); the action logits are the same with and without it, and only the visual tokens move its reading."""
    torch.manual_seed(0)
    kwargs = dict(
        action_dim=3, chunk_size=2, state_dim=4, num_views=1, dim_model=16, n_heads=2, n_layers=1,
        dim_feedforward=32, dropout=0.0, image_size=(32, 32), patch_size=8, vision_dim=8, vision_layers=1,
        vision_heads=2, text_dim=8, num_rois=2,
    )  # fmt: skip
    cerebellum = Cerebellum(**kwargs, probe_dim=3).eval()
    context, views, state = torch.randn(2, 3, 16), torch.rand(2, 1, 3, 32, 32), torch.randn(2, 4)
    text = (torch.randn(2, 5, 8), torch.ones(2, 5, dtype=torch.bool))
    rois, confidence = torch.rand(2, 2, 3, 16, 16), torch.ones(2, 2)
    with torch.no_grad():
        logits, reading = cerebellum(context, views, text, state, rois, confidence, probe=True)
        assert reading.shape == (2, 3) and reading.dtype == torch.float32
        torch.testing.assert_close(logits, cerebellum(context, views, text, state, rois, confidence))
        # Context, instruction and state are not visual tokens: the probe's reading ignores them.
        other = cerebellum(context.flip(0), views, (text[0].flip(0), text[1]), -state, rois, confidence, probe=True)
        torch.testing.assert_close(other[1], reading)
        assert not torch.allclose(other[0], logits)
        # Views and ROIs are: each moves it, and an unusable ROI (confidence 0) is masked out of it.
        assert not torch.allclose(cerebellum(context, views.flip(-1), text, state, rois, confidence, probe=True)[1],
                                  reading)  # fmt: skip
        assert not torch.allclose(cerebellum(context, views, text, state, rois.flip(-1), confidence, probe=True)[1],
                                  reading)  # fmt: skip
        off = torch.tensor([[1.0, 0.0], [1.0, 0.0]])
        masked = cerebellum(context, views, text, state, rois, off, probe=True)[1]
        scrambled = rois.clone()
        scrambled[:, 1] = torch.rand_like(scrambled[:, 1])
        torch.testing.assert_close(cerebellum(context, views, text, state, scrambled, off, probe=True)[1], masked)
    # Its gradient reaches the ViT: the probe teaches the visual tokens.
    cerebellum.train()
    _, reading = cerebellum(context, views, text, state, rois, confidence, probe=True)
    reading.square().sum().backward()
    assert cerebellum.vit.patch_embedding.weight.grad.abs().sum() > 0
    assert cerebellum.action_queries.grad is None or cerebellum.action_queries.grad.abs().sum() == 0
    with pytest.raises(ValueError, match="probe_dim"):
        Cerebellum(**kwargs)(context, views, text, state, rois, confidence, probe=True)
