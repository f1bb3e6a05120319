"""Structured prompts for the frozen Cerebrum (paper §Structured Prompts, Appendix "Structured Prompt Templates").

Three templates:

- ``concise``: the appendix's one-liner ``what the robot do to :{task}`` (verbatim, including its grammar).
- ``extended``: one line per JSON field. The paper names this template but does not print it; the wording
  here is ours and is versioned through ``prompt_id`` / ``prompt_hash``.
- ``json``: a JSON object with the fields ``goal``, ``constraints``, ``objects``, ``failure_cases``,
  ``environment`` (the paper's default for training and inference).

In training mode only, the JSON field order is shuffled with probability ``shuffle_prob`` (paper: 0.5) and a
seeded synonym augmentation may rewrite words without changing semantics. Light normalization (lowercase,
collapsed whitespace) is applied in every mode, so inference sees the canonical prompt the training
distribution is centred on.

Pure Python: nothing here imports torch or transformers.
"""

from __future__ import annotations

import hashlib
import json
import random
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

PROMPT_FIELDS: tuple[str, ...] = ("goal", "constraints", "objects", "failure_cases", "environment")
"""Canonical order of the JSON prompt fields (paper Appendix)."""

PROMPT_TEMPLATES: tuple[str, ...] = ("concise", "extended", "json")

# Versioned template definitions. Changing any of these strings changes `prompt_hash`, which the Stage-A
# feature cache uses to refuse stale features; bump the version suffix of the id when you edit one.
_TEMPLATE_IDS: dict[str, str] = {"concise": "concise-v1", "extended": "extended-v1", "json": "json-v1"}
_CONCISE_FORMAT = "what the robot do to :{task}"
_EXTENDED_LABELS: dict[str, str] = {
    "goal": "goal",
    "constraints": "constraints",
    "objects": "objects",
    "failure_cases": "failure cases",
    "environment": "environment",
}
_EXTENDED_SUFFIX = "what should the robot do?"
_NORMALIZATION_ID = "lowercase+collapse-whitespace-v1"

DEFAULT_SYNONYMS: dict[str, tuple[str, ...]] = {
    "put": ("place", "set"),
    "place": ("put", "set"),
    "move": ("shift",),
    "grab": ("grasp",),
    "grasp": ("grab",),
    "object": ("item",),
    "cloth": ("fabric",),
    "into": ("inside",),
    "container": ("receptacle",),
}
"""Small meaning-preserving word table for instruction augmentation; pass your own for other domains."""


def normalize_text(text: str) -> str:
    """Light normalization from the paper: lowercase and collapse/trim whitespace."""
    return re.sub(r"\s+", " ", text).strip().lower()


@dataclass(frozen=True)
class PromptFields:
    """The per-task JSON prompt fields (paper Appendix). Lists are kept as tuples so instances hash.

    Foreign datasets only carry the task string: `from_task` fills ``goal`` with it and leaves the rest empty.
    """

    goal: str
    constraints: tuple[str, ...] = ()
    objects: tuple[str, ...] = ()
    failure_cases: tuple[str, ...] = ()
    environment: str = ""

    @classmethod
    def from_task(cls, task: str) -> PromptFields:
        if not isinstance(task, str):
            raise TypeError(f"Expected the task instruction as a str, got {type(task).__name__}: {task!r}")
        return cls(goal=task)

    @classmethod
    def from_dict(cls, data: Mapping[str, object]) -> PromptFields:
        """Build from a meta-table row such as ``{"goal": ..., "objects": [...], ...}``."""
        unknown = set(data) - set(PROMPT_FIELDS)
        if unknown:
            raise ValueError(f"Unknown prompt fields {sorted(unknown)}; expected a subset of {list(PROMPT_FIELDS)}.")
        if not data.get("goal"):
            raise ValueError(f"Prompt fields need a non-empty 'goal', got {dict(data)!r}.")

        def as_tuple(name: str) -> tuple[str, ...]:
            value = data.get(name, ())
            if isinstance(value, str):
                return (value,) if value else ()
            return tuple(str(v) for v in value)  # type: ignore[union-attr]

        return cls(
            goal=str(data["goal"]),
            constraints=as_tuple("constraints"),
            objects=as_tuple("objects"),
            failure_cases=as_tuple("failure_cases"),
            environment=str(data.get("environment", "")),
        )

    def as_dict(self) -> dict[str, str | list[str]]:
        return {
            "goal": self.goal,
            "constraints": list(self.constraints),
            "objects": list(self.objects),
            "failure_cases": list(self.failure_cases),
            "environment": self.environment,
        }


@dataclass(frozen=True)
class SynonymAugmenter:
    """Seeded word-level synonym substitution (paper: "instruction augmentation (synonym substitution)").

    Each whole word found in ``synonyms`` is replaced with probability ``prob`` by one of its synonyms, drawn
    from the caller's ``random.Random``: the same seed gives the same rewrite.
    """

    synonyms: Mapping[str, Sequence[str]] = field(default_factory=lambda: dict(DEFAULT_SYNONYMS))
    prob: float = 0.2

    def __post_init__(self) -> None:
        if not 0.0 <= self.prob <= 1.0:
            raise ValueError(f"SynonymAugmenter.prob must be in [0, 1], got {self.prob=}")

    def __call__(self, text: str, rng: random.Random) -> str:
        def substitute(match: re.Match[str]) -> str:
            word = match.group(0)
            options = self.synonyms.get(word)
            # Draw for every candidate word so the rewrite depends on the seed alone, not on earlier hits.
            draw = rng.random()
            if not options or draw >= self.prob:
                return word
            return options[rng.randrange(len(options))]

        return re.sub(r"[a-z]+", substitute, text)


class PromptBuilder:
    """Renders the Cerebrum prompt for one task (paper §Structured Prompts).

    Args:
        template: one of ``"concise"``, ``"extended"``, ``"json"``.
        shuffle_prob: probability of shuffling the JSON field order in training (paper: 0.5).
        augmenter: synonym augmentation applied in training only; ``None`` disables it.
        seed: seed of the builder's own RNG, used when `render` gets no ``rng``.
    """

    def __init__(
        self,
        template: str = "json",
        shuffle_prob: float = 0.5,
        augmenter: SynonymAugmenter | None = None,
        seed: int = 0,
    ) -> None:
        if template not in PROMPT_TEMPLATES:
            raise ValueError(
                f"Unknown prompt template {template!r}; expected one of {list(PROMPT_TEMPLATES)}. "
                "Set it with --policy.prompt_template=<name>."
            )
        if not 0.0 <= shuffle_prob <= 1.0:
            raise ValueError(f"shuffle_prob must be in [0, 1], got {shuffle_prob=}")
        self.template = template
        self.shuffle_prob = shuffle_prob
        self.augmenter = augmenter
        self.rng = random.Random(seed)

    @property
    def prompt_id(self) -> str:
        """Versioned template name recorded in the feature cache (e.g. ``"json-v1"``)."""
        return _TEMPLATE_IDS[self.template]

    @property
    def prompt_hash(self) -> str:
        """Stable SHA-256 of everything that defines the canonical prompt: template text and normalization.

        Independent of the process (no Python ``hash``), so a cache built on one machine is recognised on another.
        """
        definitions: dict[str, object] = {
            "concise": _CONCISE_FORMAT,
            "extended": [_EXTENDED_LABELS[name] for name in PROMPT_FIELDS] + [_EXTENDED_SUFFIX],
            "json": list(PROMPT_FIELDS),
        }
        spec = {
            "prompt_id": self.prompt_id,
            "normalization": _NORMALIZATION_ID,
            "definition": definitions[self.template],
        }
        return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()

    def render(
        self,
        fields: PromptFields | str,
        *,
        training: bool = False,
        rng: random.Random | None = None,
    ) -> str:
        """Render one prompt. ``training=False`` always gives the canonical prompt (no shuffle, no synonyms)."""
        if isinstance(fields, str):
            fields = PromptFields.from_task(fields)
        rng = self.rng if rng is None else rng
        values = {name: self._normalized(getattr(fields, name)) for name in PROMPT_FIELDS}
        if training and self.augmenter is not None:
            values = {name: self._augmented(value, rng) for name, value in values.items()}

        if self.template == "concise":
            return _CONCISE_FORMAT.format(task=values["goal"])
        if self.template == "extended":
            lines = [f"{_EXTENDED_LABELS[name]}: {self._as_text(values[name])}" for name in PROMPT_FIELDS]
            return "\n".join([*lines, _EXTENDED_SUFFIX])

        order = list(PROMPT_FIELDS)
        if training and rng.random() < self.shuffle_prob:
            rng.shuffle(order)
        return json.dumps({name: values[name] for name in order}, ensure_ascii=False)

    @staticmethod
    def _normalized(value: str | tuple[str, ...]) -> str | list[str]:
        if isinstance(value, str):
            return normalize_text(value)
        return [normalize_text(v) for v in value]

    def _augmented(self, value: str | list[str], rng: random.Random) -> str | list[str]:
        assert self.augmenter is not None
        if isinstance(value, str):
            return self.augmenter(value, rng)
        return [self.augmenter(v, rng) for v in value]

    @staticmethod
    def _as_text(value: str | list[str]) -> str:
        if isinstance(value, str):
            return value or "none"
        return ", ".join(value) if value else "none"


def prompt_table_from_meta(meta: dict | None) -> dict | None:
    """{task: prompt fields} from a dataset's ``meta/saivla.json`` content (None for datasets without it)."""
    if not meta or not meta.get("tasks"):
        return None
    return {task: entry["prompt_fields"] for task, entry in meta["tasks"].items() if entry.get("prompt_fields")}


def prompt_fields_for(task: str, table: dict | None) -> PromptFields:
    """The JSON prompt fields of ``task``: its row of the dataset's prompt table, else defaults from the task string
    (goal = task, the rest empty)."""
    if table and task in table:
        return PromptFields.from_dict(table[task])
    return PromptFields.from_task(task)
