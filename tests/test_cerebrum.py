"""The frozen Cerebrum (paper §Method "Cerebrum"), on the embedded tiny Qwen3-VL."""

import os
import subprocess
import sys

import pytest
import torch

from lerobot_saivla.cerebrum import (
    EMBEDDED_CEREBRUM_ID,
    CerebrumLoadError,
    FrozenCerebrum,
    PromptFields,
    resolve_layer_indices,
)
from tests.tiny_models import EMBEDDED_HIDDEN_SIZE, EMBEDDED_NUM_LAYERS, TINY_CEREBRUM_IMAGE_SIZE

TASKS = ["put the red cube into the pot", "move the blue cube left by 10 cm"]


@pytest.fixture
def images():
    generator = torch.Generator().manual_seed(0)
    return torch.rand(2, 3, 48, 80, generator=generator)  # (B, C, H, W), resized to 64x64 by the Cerebrum


def test_embedded_model_loads_through_from_pretrained_frozen_and_in_eval(embedded_cerebrum):
    vlm = embedded_cerebrum.vlm
    assert type(vlm).__name__ == "Qwen3VLForConditionalGeneration"
    assert type(embedded_cerebrum.processor).__name__ == "Qwen3VLProcessor"
    assert embedded_cerebrum.num_layers == EMBEDDED_NUM_LAYERS
    assert all(not p.requires_grad for p in vlm.parameters())
    embedded_cerebrum.train()
    try:
        assert embedded_cerebrum.training and not vlm.training
        assert not any(m.training for m in vlm.modules())
    finally:
        embedded_cerebrum.eval()


def test_default_layers_are_early_mid_late_with_the_models_shapes(embedded_cerebrum, images):
    assert embedded_cerebrum.layer_indices == (1, 4, EMBEDDED_NUM_LAYERS)
    features = embedded_cerebrum(images, TASKS)
    assert features.layer_indices == (1, 4, 6)
    batch, tokens = features.attention_mask.shape
    assert batch == 2
    assert [tuple(h.shape) for h in features.hidden_states] == [(2, tokens, EMBEDDED_HIDDEN_SIZE)] * 3
    assert all(h.dtype == torch.float16 for h in features.hidden_states)
    assert features.attention_mask.dtype == torch.bool
    # The two prompts differ in length: the shorter one is padded and masked.
    assert features.attention_mask.sum(1).tolist()[0] != features.attention_mask.sum(1).tolist()[1]


def test_selected_layers_are_the_vlms_own_hidden_states(embedded_cerebrum, images):
    cerebrum = FrozenCerebrum(
        EMBEDDED_CEREBRUM_ID,
        layer_indices=[0, 2, -1],
        image_size=TINY_CEREBRUM_IMAGE_SIZE,
        feature_dtype="float32",
    )
    features = cerebrum(images, TASKS)
    assert features.layer_indices == (0, 2, 6)
    # Recompute with the VLM directly, the way a user would without our wrapper.
    texts = [
        cerebrum.processor.apply_chat_template(
            [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": p}]}],
            add_generation_prompt=True,
            tokenize=False,
        )
        for p in features.prompts
    ]
    views = [cerebrum._prepare_view(image) for image in images]
    inputs = cerebrum.processor(text=texts, images=views, return_tensors="pt", padding=True)
    with torch.no_grad():
        reference = cerebrum.vlm(**inputs, output_hidden_states=True).hidden_states
    for ours, index in zip(features.hidden_states, (0, 2, 6), strict=True):
        assert torch.equal(ours, reference[index])


def test_same_image_and_prompt_give_bit_identical_features(embedded_cerebrum, images):
    first = embedded_cerebrum(images, TASKS)
    second = embedded_cerebrum(images.clone(), list(TASKS))
    assert first.prompts == second.prompts
    assert torch.equal(first.attention_mask, second.attention_mask)
    for a, b in zip(first.hidden_states, second.hidden_states, strict=True):
        assert torch.equal(a, b)


def test_uint8_and_float_images_give_the_same_features(embedded_cerebrum):
    pixels = torch.randint(0, 256, (1, 3, 64, 64), dtype=torch.uint8, generator=torch.Generator().manual_seed(1))
    from_uint8 = embedded_cerebrum(pixels, TASKS[:1])
    from_float = embedded_cerebrum(pixels.float() / 255.0, TASKS[:1])
    for a, b in zip(from_uint8.hidden_states, from_float.hidden_states, strict=True):
        assert torch.equal(a, b)


def test_cerebrum_stays_frozen_through_an_optimizer_step(embedded_cerebrum, images):
    before = {name: p.detach().clone() for name, p in embedded_cerebrum.vlm.named_parameters()}
    head = torch.nn.Linear(EMBEDDED_HIDDEN_SIZE, 1)
    # An optimizer over everything, as a careless training loop would build it.
    optimizer = torch.optim.AdamW([*embedded_cerebrum.parameters(), *head.parameters()], lr=1.0)
    features = embedded_cerebrum(images, TASKS)
    loss = sum(head(h.float()).pow(2).mean() for h in features.hidden_states)
    loss.backward()
    optimizer.step()
    assert head.weight.grad is not None and head.weight.grad.abs().sum() > 0
    for name, param in embedded_cerebrum.vlm.named_parameters():
        assert param.grad is None, name
        assert torch.equal(param, before[name]), name


def test_training_mode_shuffles_prompts_and_eval_restores_the_canonical_prompt(embedded_cerebrum):
    canonical = embedded_cerebrum.render_prompts(TASKS)
    embedded_cerebrum.train()
    try:
        augmented = [embedded_cerebrum.render_prompts(TASKS) for _ in range(10)]
    finally:
        embedded_cerebrum.eval()
    assert any(prompts != canonical for prompts in augmented)
    assert embedded_cerebrum.render_prompts(TASKS) == canonical


def test_multiple_views_per_sample_and_prompt_fields(embedded_cerebrum):
    views = torch.rand(2, 2, 3, 64, 64, generator=torch.Generator().manual_seed(2))  # (B, V, C, H, W)
    one_view = embedded_cerebrum(views[:, 0], TASKS)
    two_views = embedded_cerebrum(views, TASKS)
    vision_tokens_per_view = 4  # 64x64 image, 16-px patches merged 2x2
    assert two_views.attention_mask.shape[1] == one_view.attention_mask.shape[1] + vision_tokens_per_view + 2
    fields = [PromptFields(goal=t, objects=("cube", "pot")) for t in TASKS]
    with_fields = embedded_cerebrum(views[:, 0], fields)
    assert '"objects": ["cube", "pot"]' in with_fields.prompts[0]


def test_layer_resolution_rules_and_errors():
    assert resolve_layer_indices(28) == (1, 15, 28)
    assert resolve_layer_indices(6, fractions=[0.0, 1.0]) == (1, 6)
    assert resolve_layer_indices(6, indices=[-1, 0, 3]) == (6, 0, 3)
    with pytest.raises(ValueError, match=r"valid indices are 0\.\.6 .* or -7\.\.-1"):
        resolve_layer_indices(6, indices=[7], model_id="tiny")
    with pytest.raises(ValueError, match=r"in \[0, 1\]"):
        resolve_layer_indices(6, fractions=[1.5])
    with pytest.raises(ValueError, match="not both"):
        resolve_layer_indices(6, indices=[1], fractions=[0.5])


def test_layer_index_beyond_the_models_depth_lists_the_valid_range():
    with pytest.raises(
        ValueError, match=r"embedded:tiny-qwen3-vl, which has 6 decoder layers: valid indices are 0\.\.6"
    ):
        FrozenCerebrum(EMBEDDED_CEREBRUM_ID, layer_indices=[1, 12])


def test_batch_whose_images_and_instructions_disagree_in_length(embedded_cerebrum, images):
    with pytest.raises(ValueError, match="2 image samples but 3 instructions"):
        embedded_cerebrum(images, [*TASKS, "fold the cloth"])
    with pytest.raises(TypeError, match="list of strings"):
        embedded_cerebrum(images[:1], "put the cube into the pot")
    with pytest.raises(ValueError, match=r"\(B, C, H, W\) or \(B, V, C, H, W\)"):
        embedded_cerebrum(images[0, 0], TASKS)
    with pytest.raises(ValueError, match="NaN or inf"):
        embedded_cerebrum(torch.full((1, 3, 64, 64), float("nan")), TASKS[:1])


def test_missing_local_path_names_it():
    with pytest.raises(CerebrumLoadError, match="does not exist"):
        FrozenCerebrum("./no/such/model_dir")


def test_unreachable_model_id_offline_names_the_id_and_the_local_path_fix(tmp_path):
    code = "from lerobot_saivla.cerebrum import FrozenCerebrum\nFrozenCerebrum('Qwen/Qwen3-VL-2B-Instruct')\n"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_HOME": str(tmp_path / "empty_hf_home")}
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert result.returncode != 0
    assert "CerebrumLoadError" in result.stderr
    assert "Could not load the Cerebrum VLM 'Qwen/Qwen3-VL-2B-Instruct'" in result.stderr
    assert "--policy.cerebrum_model_id=/path/to/model_dir" in result.stderr
    assert EMBEDDED_CEREBRUM_ID in result.stderr


def test_identity_covers_what_changes_the_features(embedded_cerebrum):
    identity = embedded_cerebrum.identity
    assert identity["model_id"] == EMBEDDED_CEREBRUM_ID
    assert identity["revision"] == "v1"
    assert identity["layer_indices"] == [1, 4, 6]
    assert identity["image_size"] == list(TINY_CEREBRUM_IMAGE_SIZE)
    assert identity["feature_dtype"] == "float16"
    assert identity["prompt_hash"] == embedded_cerebrum.prompt_builder.prompt_hash
