"""Cerebrum: the frozen VLM and its prompts (paper §Method "Cerebrum", §Structured Prompts)."""

from lerobot_saivla.cerebrum.embedded import EMBEDDED_CEREBRUM_ID, embedded_cerebrum_dir
from lerobot_saivla.cerebrum.model import (
    CerebrumFeatures,
    CerebrumLoadError,
    FrozenCerebrum,
    resolve_layer_indices,
)
from lerobot_saivla.cerebrum.prompts import (
    PROMPT_FIELDS,
    PROMPT_TEMPLATES,
    PromptBuilder,
    PromptFields,
    SynonymAugmenter,
    normalize_text,
)

__all__ = [
    "EMBEDDED_CEREBRUM_ID",
    "PROMPT_FIELDS",
    "PROMPT_TEMPLATES",
    "CerebrumFeatures",
    "CerebrumLoadError",
    "FrozenCerebrum",
    "PromptBuilder",
    "PromptFields",
    "SynonymAugmenter",
    "embedded_cerebrum_dir",
    "normalize_text",
    "resolve_layer_indices",
]
