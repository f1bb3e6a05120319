"""The embedded offline Cerebrum: a tiny Qwen3-VL shipped inside the package.

It has the real Qwen3-VL architecture (vision tower with deepstack mergers, M-RoPE text decoder), a byte-level
BPE tokenizer with the Qwen vision special tokens and the Qwen chat-template shape, and loads through the very
same ``AutoModelForImageTextToText`` / ``AutoProcessor.from_pretrained`` path as a Hub checkpoint. Its
weights are a seeded random initialisation: **it has no pretrained semantics** and exists so that demos and
tests run offline. Real use names a real checkpoint (default ``Qwen/Qwen3-VL-2B-Instruct``).

The files are written once by `build_embedded_cerebrum` and committed: a seeded init can change between
torch / transformers releases, and the Stage-A feature cache hashes depend on the exact weights.

Regenerate (only when you mean to change the shipped model, then bump ``EMBEDDED_CEREBRUM_REVISION``)::

    python -m lerobot_saivla.cerebrum.embedded --output-dir lerobot_saivla/cerebrum/assets/tiny_qwen3_vl
"""

from __future__ import annotations

import argparse
from pathlib import Path

from lerobot_saivla.cerebrum.prompts import PROMPT_TEMPLATES, PromptBuilder, PromptFields

EMBEDDED_CEREBRUM_ID = "embedded:tiny-qwen3-vl"
"""Model id that selects the shipped model (``:`` cannot occur in a Hub id, so it never shadows one)."""

EMBEDDED_CEREBRUM_REVISION = "v1"
"""Version of the shipped files; part of the Cerebrum identity that Stage-A caches hash."""

_ASSET_DIR = Path(__file__).parent / "assets" / "tiny_qwen3_vl"

# Architecture of the shipped model. Text decoder: 6 layers so that early / mid / late are distinct layers.
_TEXT_CONFIG = dict(
    hidden_size=64,
    intermediate_size=128,
    num_hidden_layers=6,
    num_attention_heads=4,
    num_key_value_heads=2,
    head_dim=16,
    max_position_embeddings=4096,
    # M-RoPE splits head_dim / 2 = 8 rotary frequencies into (temporal, height, width) sections.
    rope_parameters={"rope_type": "default", "rope_theta": 10000.0, "mrope_section": [4, 2, 2]},
)
_VISION_CONFIG = dict(
    depth=2,
    hidden_size=32,
    intermediate_size=64,
    num_heads=2,
    patch_size=16,
    spatial_merge_size=2,
    temporal_patch_size=2,
    out_hidden_size=64,  # = text hidden size
    num_position_embeddings=256,
    deepstack_visual_indexes=[0],
)
_MIN_PIXELS = 32 * 32  # one merged 2x2 patch group: lets tests use 64x64 images (4 vision tokens)
_MAX_PIXELS = 1024 * 1024
_VOCAB_SIZE = 1024
_SEED = 20260301

_SPECIAL_TOKENS = (
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|image_pad|>",
    "<|video_pad|>",
)

# Same message layout as Qwen3-VL's own chat template (images first inside the user turn).
_CHAT_TEMPLATE = (
    "{% for message in messages %}<|im_start|>{{ message['role'] }}\n"
    "{% if message['content'] is string %}{{ message['content'] }}"
    "{% else %}{% for content in message['content'] %}"
    "{% if content['type'] == 'image' %}<|vision_start|><|image_pad|><|vision_end|>"
    "{% elif content['type'] == 'text' %}{{ content['text'] }}{% endif %}"
    "{% endfor %}{% endif %}<|im_end|>\n{% endfor %}"
    "{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)


def embedded_cerebrum_dir() -> Path:
    """Directory of the shipped model files (inside the installed package)."""
    if not (_ASSET_DIR / "config.json").is_file():
        raise FileNotFoundError(
            f"The embedded Cerebrum files are missing from {_ASSET_DIR}. The package was installed without its "
            "package data; reinstall it (`pip install --force-reinstall lerobot_policy_saivla`)."
        )
    return _ASSET_DIR


def _tokenizer_corpus() -> list[str]:
    """Deterministic corpus: the prompt templates and the vocabulary of tabletop manipulation instructions."""
    objects = [
        "red cube",
        "blue cube",
        "green cylinder",
        "yellow ball",
        "banana",
        "cup",
        "bowl",
        "pot",
        "lid",
        "cloth",
        "towel",
        "shirt",
        "sponge",
        "spoon",
        "object",
        "block",
        "bottle",
        "plate",
    ]
    verbs = ["put", "place", "move", "push", "pick up", "fold", "lift", "open", "close", "grasp", "drop"]
    directions = ["left", "right", "forward", "backward", "up", "down"]
    instructions = []
    for verb in verbs:
        for obj in objects:
            instructions.append(f"{verb} the {obj} into the pot")
            for direction in directions:
                for cm in (2, 5, 10, 15, 20):
                    instructions.append(f"{verb} the {obj} {direction} by {cm} cm")
    instructions += ["fold the cloth in half", "fold the towel twice", "flatten the shirt", "use both arms"]
    fields = PromptFields(
        goal="put the red cube into the pot",
        constraints=("do not collide with the table", "keep the gripper upright"),
        objects=("red cube", "pot"),
        failure_cases=("the cube slips from the gripper", "the pot is knocked over"),
        environment="a table with two robot arms",
    )
    prompts = [PromptBuilder(name).render(fields) for name in PROMPT_TEMPLATES]
    return instructions + prompts * 20


def build_embedded_cerebrum(output_dir: str | Path) -> Path:
    """Write the tiny Qwen3-VL (config, safetensors weights, tokenizer, processor) to ``output_dir``."""
    import torch
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import (
        PreTrainedTokenizerFast,
        Qwen2VLImageProcessor,
        Qwen3VLConfig,
        Qwen3VLForConditionalGeneration,
        Qwen3VLProcessor,
        Qwen3VLVideoProcessor,
    )

    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)

    bpe = Tokenizer(models.BPE())
    bpe.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    bpe.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=_VOCAB_SIZE,
        special_tokens=list(_SPECIAL_TOKENS),
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    bpe.train_from_iterator(_tokenizer_corpus(), trainer)
    tokenizer = PreTrainedTokenizerFast(
        tokenizer_object=bpe,
        eos_token="<|im_end|>",
        pad_token="<|endoftext|>",
        additional_special_tokens=list(_SPECIAL_TOKENS[1:]),
    )
    token_id = {token: tokenizer.convert_tokens_to_ids(token) for token in _SPECIAL_TOKENS}

    config = Qwen3VLConfig(
        text_config=dict(_TEXT_CONFIG, vocab_size=len(tokenizer), pad_token_id=token_id["<|endoftext|>"]),
        vision_config=dict(_VISION_CONFIG),
        image_token_id=token_id["<|image_pad|>"],
        video_token_id=token_id["<|video_pad|>"],
        vision_start_token_id=token_id["<|vision_start|>"],
        vision_end_token_id=token_id["<|vision_end|>"],
    )
    torch.manual_seed(_SEED)
    model = Qwen3VLForConditionalGeneration(config).eval()

    # Qwen3-VL's own preprocessing constants (patch 16, 2x2 merge, mean / std 0.5).
    patch = dict(patch_size=16, merge_size=2, temporal_patch_size=2, image_mean=[0.5] * 3, image_std=[0.5] * 3)
    size = {"shortest_edge": _MIN_PIXELS, "longest_edge": _MAX_PIXELS}
    processor = Qwen3VLProcessor(
        image_processor=Qwen2VLImageProcessor(size=size, **patch),
        tokenizer=tokenizer,
        video_processor=Qwen3VLVideoProcessor(size=size, **patch),
        chat_template=_CHAT_TEMPLATE,
    )
    model.save_pretrained(output_dir, safe_serialization=True)
    processor.save_pretrained(output_dir)
    return output_dir


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--output-dir", type=Path, required=True, help="Where to write the model files.")
    args = parser.parse_args(argv)
    path = build_embedded_cerebrum(args.output_dir)
    print(f"Wrote the embedded Cerebrum to {path}")


if __name__ == "__main__":
    main()
