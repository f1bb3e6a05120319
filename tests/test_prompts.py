"""Prompt templates (paper Appendix "Structured Prompt Templates")."""

import json
import random
import subprocess
import sys

import pytest

from lerobot_saivla.cerebrum.prompts import (
    PROMPT_FIELDS,
    PromptBuilder,
    PromptFields,
    SynonymAugmenter,
    normalize_text,
)

FIELDS = PromptFields(
    goal="Put the RED cube   into the pot ",
    constraints=("Do not touch the lid",),
    objects=("red cube", "pot"),
    failure_cases=("cube slips",),
    environment="Kitchen table",
)


def test_concise_template_is_the_papers_one_liner():
    assert (
        PromptBuilder("concise").render("Put the cube into the pot")
        == "what the robot do to :put the cube into the pot"
    )


def test_normalization_lowercases_and_collapses_whitespace():
    assert normalize_text("  Put\tthe  RED\ncube ") == "put the red cube"
    rendered = json.loads(PromptBuilder("json").render(FIELDS))
    assert rendered["goal"] == "put the red cube into the pot"
    assert rendered["environment"] == "kitchen table"


def test_json_template_has_all_fields_in_canonical_order_at_inference():
    builder = PromptBuilder("json", shuffle_prob=1.0, augmenter=SynonymAugmenter(prob=1.0))
    for _ in range(20):
        prompt = builder.render(FIELDS, training=False)
        assert list(json.loads(prompt)) == list(PROMPT_FIELDS)
        assert json.loads(prompt)["objects"] == ["red cube", "pot"]


def test_json_shuffle_only_in_training_with_probability_half():
    builder = PromptBuilder("json", shuffle_prob=0.5, seed=3)
    orders = [tuple(json.loads(builder.render(FIELDS, training=True))) for _ in range(400)]
    shuffled = sum(order != PROMPT_FIELDS for order in orders)
    # A shuffle returns the canonical order with probability 1/120, so ~0.5 * 119/120 of prompts differ.
    assert 0.40 < shuffled / len(orders) < 0.60
    assert all(sorted(order) == sorted(PROMPT_FIELDS) for order in orders)


def test_json_template_is_deterministic_under_a_seed():
    def draws(seed):
        builder = PromptBuilder("json", augmenter=SynonymAugmenter(prob=0.5), seed=seed)
        return [builder.render(FIELDS, training=True) for _ in range(30)]

    assert draws(7) == draws(7)
    assert draws(7) != draws(8)
    # An explicit RNG overrides the builder's own.
    builder = PromptBuilder("json")
    assert builder.render(FIELDS, training=True, rng=random.Random(1)) == builder.render(
        FIELDS, training=True, rng=random.Random(1)
    )


def test_synonyms_are_seeded_and_training_only():
    augmenter = SynonymAugmenter({"put": ("place",), "pot": ("pan",)}, prob=1.0)
    assert augmenter("put the cube into the pot", random.Random(0)) == "place the cube into the pan"
    builder = PromptBuilder("concise", augmenter=augmenter)
    assert builder.render("put it in the pot", training=True) == "what the robot do to :place it in the pan"
    assert builder.render("put it in the pot", training=False) == "what the robot do to :put it in the pot"
    with pytest.raises(ValueError, match="prob"):
        SynonymAugmenter(prob=1.5)


def test_extended_template_lists_every_field():
    prompt = PromptBuilder("extended").render(FIELDS)
    assert prompt.splitlines()[0] == "goal: put the red cube into the pot"
    assert "objects: red cube, pot" in prompt
    assert "environment: kitchen table" in prompt
    assert PromptBuilder("extended").render("fold the cloth").count("none") == 4


def test_prompt_ids_and_hashes_are_stable_across_processes_and_distinct():
    code = (
        "from lerobot_saivla.cerebrum.prompts import PromptBuilder;"
        "print(' '.join(PromptBuilder(t).prompt_hash for t in ('concise', 'extended', 'json')))"
    )
    runs = [
        subprocess.run(
            [sys.executable, "-c", code],
            capture_output=True,
            text=True,
            check=True,
            env={"PYTHONHASHSEED": seed},
        ).stdout.split()
        for seed in ("1", "2")
    ]
    assert runs[0] == runs[1]
    assert runs[0] == [PromptBuilder(t).prompt_hash for t in ("concise", "extended", "json")]
    assert len(set(runs[0])) == 3
    assert PromptBuilder("json").prompt_id == "json-v1"
    # Augmentation settings do not change the canonical prompt, so they do not change its hash.
    assert PromptBuilder("json", shuffle_prob=0.0).prompt_hash == PromptBuilder("json").prompt_hash


def test_prompt_fields_from_meta_rows_and_bad_input():
    fields = PromptFields.from_dict({"goal": "fold", "objects": ["cloth"], "constraints": "gently"})
    assert fields.objects == ("cloth",) and fields.constraints == ("gently",)
    assert fields.as_dict()["failure_cases"] == []
    with pytest.raises(ValueError, match="Unknown prompt fields"):
        PromptFields.from_dict({"goal": "fold", "colour": "red"})
    with pytest.raises(ValueError, match="goal"):
        PromptFields.from_dict({"objects": ["cloth"]})
    with pytest.raises(ValueError, match="Unknown prompt template 'yaml'"):
        PromptBuilder("yaml")
    with pytest.raises(TypeError, match="str"):
        PromptFields.from_task(3)
