"""The frozen Cerebrum: a Hugging Face VLM exposing early / mid / late hidden states (paper §Method "Cerebrum").

The VLM and its tokenizer / processor / prompt template stay fixed: every parameter has
``requires_grad=False``, the network stays in eval mode whatever ``.train()`` is called with, and features
are computed under ``torch.no_grad``. Projection, fusion and pooling of these states belong to the trainable
Pons adapter on the Cerebellum side, so nothing here learns.

The module's own ``training`` flag only switches prompt augmentation (JSON field shuffle, synonyms), which
the paper applies in training only.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lerobot_saivla.cerebrum.embedded import (
    EMBEDDED_CEREBRUM_ID,
    EMBEDDED_CEREBRUM_REVISION,
    embedded_cerebrum_dir,
)
from lerobot_saivla.cerebrum.prompts import PromptBuilder, PromptFields, SynonymAugmenter

DEFAULT_LAYER_FRACTIONS: tuple[float, ...] = (0.0, 0.5, 1.0)
"""Early / mid / late: the first, middle and last decoder layer (the paper's l_1, l_m, l_L)."""

_DTYPES = {"float32": torch.float32, "float16": torch.float16, "bfloat16": torch.bfloat16}


class CerebrumLoadError(OSError):
    """The Cerebrum VLM could not be loaded (unknown id, offline without a local copy, missing files)."""


@dataclass
class CerebrumFeatures:
    """Multi-layer hidden states of one Cerebrum call.

    Attributes:
        hidden_states: one tensor per selected layer, each (B, T, d_l), in ``feature_dtype``.
        attention_mask: (B, T) bool, True on real tokens (prompts of different length are right-padded).
        layer_indices: index of each selected layer in the model's ``hidden_states`` tuple
            (0 = embedding output, i = output of decoder layer i).
        prompts: the rendered prompt of each sample (what the VLM read, before its chat template).
    """

    hidden_states: list[Tensor]
    attention_mask: Tensor
    layer_indices: tuple[int, ...]
    prompts: list[str]


def resolve_layer_indices(
    num_layers: int,
    indices: Sequence[int] | None = None,
    fractions: Sequence[float] | None = None,
    *,
    model_id: str = "the model",
) -> tuple[int, ...]:
    """Map a layer selection onto the ``hidden_states`` tuple of a decoder with ``num_layers`` layers.

    ``hidden_states`` has ``num_layers + 1`` entries: 0 is the embedding output and ``i`` the output of decoder
    layer ``i``. Explicit ``indices`` may be negative (Python style, ``-1`` = last layer). ``fractions`` are
    fractions of depth over the decoder layers: 0.0 is layer 1, 1.0 is layer ``num_layers``.
    """
    if indices is not None and fractions is not None:
        raise ValueError("Give Cerebrum layers either as indices or as fractions of depth, not both.")
    if indices is not None:
        if len(indices) == 0:
            raise ValueError("At least one Cerebrum layer index is required, got an empty list.")
        valid = range(-(num_layers + 1), num_layers + 1)
        resolved = []
        for index in indices:
            if index not in valid:
                raise ValueError(
                    f"Cerebrum layer index {index} is out of range for {model_id}, which has {num_layers} "
                    f"decoder layers: valid indices are 0..{num_layers} (0 = embedding output, "
                    f"{num_layers} = last layer) or -{num_layers + 1}..-1 counted from the end."
                )
            resolved.append(index % (num_layers + 1))
        return tuple(resolved)

    fractions = DEFAULT_LAYER_FRACTIONS if fractions is None else fractions
    if len(fractions) == 0:
        raise ValueError("At least one Cerebrum layer fraction is required, got an empty list.")
    for fraction in fractions:
        if not 0.0 <= fraction <= 1.0:
            raise ValueError(
                f"Cerebrum layer fractions must be in [0, 1] (0 = first decoder layer, 1 = last), got {fraction}."
            )
    return tuple(1 + math.floor(fraction * (num_layers - 1) + 0.5) for fraction in fractions)


def resolve_model_path(model_id: str) -> str:
    """The embedded id maps to the shipped directory; anything else is passed to ``from_pretrained`` as is."""
    if model_id == EMBEDDED_CEREBRUM_ID:
        return str(embedded_cerebrum_dir())
    return model_id


@functools.lru_cache(maxsize=8)
def read_cerebrum_text_config(model_id: str, revision: str | None, trust_remote_code: bool = False):
    """The VLM's text config (layers, hidden size) from its config file alone, no weights; read once per id."""
    from transformers import AutoConfig

    try:
        config = AutoConfig.from_pretrained(
            resolve_model_path(model_id), revision=revision, trust_remote_code=trust_remote_code
        )
    except OSError as err:
        raise OSError(
            f"Could not read the config of the Cerebrum {model_id!r}: {err}\nOffline, point "
            "--policy.cerebrum_model_id at a local copy, or set --policy.cerebrum_hidden_size when training on a "
            "feature cache."
        ) from err
    return config.get_text_config()


def _looks_like_local_path(model_id: str) -> bool:
    return model_id.startswith((".", "/", "~")) or Path(model_id).exists() or model_id.count("/") > 1


class FrozenCerebrum(nn.Module):
    """Frozen VLM feature provider (paper §Method "Cerebrum").

    Args:
        model_id: Hub id, local directory, or ``"embedded:tiny-qwen3-vl"`` for the shipped offline model.
        revision: Hub revision (branch, tag or commit) of ``model_id``.
        layer_indices / layer_fractions: which hidden states to expose (see `resolve_layer_indices`);
            defaults to early / mid / late.
        image_size: (H, W) every view is resized to before the processor, so the number of vision tokens is
            the same for every frame (the processor may round it to its patch grid).
        prompt_template, prompt_shuffle_prob, synonym_prob, prompt_seed: see `PromptBuilder`.
        torch_dtype: dtype the VLM runs in ("float32", "bfloat16", "float16").
        feature_dtype: dtype of the returned features. float16 by default: the Stage-A cache stores float16,
            and the live path casts to it too, so cached and live features are the same tensors.
        trust_remote_code: passed to ``from_pretrained``; off unless you trust the model repository.
        local_files_only: never touch the network (also implied by ``HF_HUB_OFFLINE=1``).
    """

    def __init__(
        self,
        model_id: str = EMBEDDED_CEREBRUM_ID,
        *,
        revision: str | None = None,
        layer_indices: Sequence[int] | None = None,
        layer_fractions: Sequence[float] | None = None,
        image_size: tuple[int, int] = (256, 256),
        prompt_template: str = "json",
        prompt_shuffle_prob: float = 0.5,
        synonym_prob: float = 0.2,
        prompt_seed: int = 0,
        torch_dtype: str = "float32",
        feature_dtype: str = "float16",
        trust_remote_code: bool = False,
        local_files_only: bool = False,
    ) -> None:
        super().__init__()
        for name, value in (("torch_dtype", torch_dtype), ("feature_dtype", feature_dtype)):
            if value not in _DTYPES:
                raise ValueError(f"Cerebrum {name} must be one of {list(_DTYPES)}, got {value!r}.")
        if len(image_size) != 2 or min(image_size) <= 0:
            raise ValueError(f"Cerebrum image_size must be (height, width) > 0, got {image_size!r}.")
        self.model_id = model_id
        self.revision = revision
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.feature_dtype = _DTYPES[feature_dtype]
        self.prompt_builder = PromptBuilder(
            prompt_template,
            shuffle_prob=prompt_shuffle_prob,
            augmenter=SynonymAugmenter(prob=synonym_prob) if synonym_prob > 0 else None,
            seed=prompt_seed,
        )
        self.vlm, self.processor = self._load(
            model_id, revision, _DTYPES[torch_dtype], trust_remote_code, local_files_only
        )
        self.vlm.eval()
        self.vlm.requires_grad_(False)
        if getattr(self.processor, "chat_template", None) is None:
            raise ValueError(
                f"The processor of {model_id} has no chat template; the Cerebrum builds its input with "
                "`processor.apply_chat_template`. Use an instruction-tuned VLM checkpoint that ships one."
            )
        self.num_layers = int(self.vlm.config.get_text_config().num_hidden_layers)
        self.layer_indices = resolve_layer_indices(self.num_layers, layer_indices, layer_fractions, model_id=model_id)
        self.hidden_size = int(self.vlm.config.get_text_config().hidden_size)
        # Start with canonical prompts; a parent policy's .train() switches augmentation on.
        self.train(False)

    @classmethod
    def from_policy_config(cls, config) -> FrozenCerebrum:
        """The Cerebrum a `SaiVLAConfig` describes (the policy's live path and Stage A build it the same way)."""
        return cls(
            config.cerebrum_model_id,
            revision=config.cerebrum_revision,
            layer_indices=config.cerebrum_layer_indices,
            layer_fractions=None if config.cerebrum_layer_indices else config.cerebrum_layer_fractions,
            image_size=tuple(config.cerebrum_image_size),
            prompt_template=config.prompt_template,
            prompt_shuffle_prob=config.prompt_shuffle_prob,
            synonym_prob=config.prompt_synonym_prob,
            prompt_seed=config.prompt_seed,
            torch_dtype=config.cerebrum_torch_dtype,
            feature_dtype=config.cerebrum_feature_dtype,
            trust_remote_code=config.cerebrum_trust_remote_code,
        )

    @staticmethod
    def _load(model_id, revision, torch_dtype, trust_remote_code, local_files_only):
        from transformers import AutoModelForImageTextToText, AutoProcessor

        path = resolve_model_path(model_id)
        if _looks_like_local_path(path) and not Path(path).expanduser().is_dir():
            raise CerebrumLoadError(
                f"The Cerebrum model path {path!r} does not exist. Pass an existing directory written by "
                f"`save_pretrained`, a Hub id such as 'Qwen/Qwen3-VL-2B-Instruct', or {EMBEDDED_CEREBRUM_ID!r}."
            )
        kwargs = dict(revision=revision, trust_remote_code=trust_remote_code, local_files_only=local_files_only)
        try:
            processor = AutoProcessor.from_pretrained(path, **kwargs)
            # safetensors only: a repository with only pickled weights (pytorch_model.bin) is refused, not unpickled
            vlm = AutoModelForImageTextToText.from_pretrained(path, dtype=torch_dtype, use_safetensors=True, **kwargs)
        except OSError as err:
            raise CerebrumLoadError(
                f"Could not load the Cerebrum VLM {model_id!r} (revision {revision or 'default'}): {err}\n"
                "If this machine is offline (HF_HUB_OFFLINE=1) or the repository is private, download it once "
                f"where the Hub is reachable (`hf download {model_id}`) into the Hugging Face cache, or point "
                "at a local copy: `--policy.cerebrum_model_id=/path/to/model_dir` for lerobot-train, "
                "`--model /path/to/model_dir` for `saivla cerebrum`. The offline test model "
                f"shipped with this package is {EMBEDDED_CEREBRUM_ID!r} (no pretrained semantics)."
            ) from err
        return vlm, processor

    def train(self, mode: bool = True) -> FrozenCerebrum:
        """Switch prompt augmentation on or off; the VLM itself always stays in eval mode."""
        self.training = mode
        self.vlm.eval()
        return self

    @property
    def identity(self) -> dict[str, object]:
        """Everything about this Cerebrum that changes its features (hashed by the Stage-A cache)."""
        revision = self.revision
        if self.model_id == EMBEDDED_CEREBRUM_ID:
            revision = EMBEDDED_CEREBRUM_REVISION
        return {
            "model_id": self.model_id,
            "revision": revision,
            "commit": getattr(self.vlm.config, "_commit_hash", None),
            "layer_indices": list(self.layer_indices),
            "image_size": list(self.image_size),
            "vlm_dtype": str(self.vlm.dtype).removeprefix("torch."),
            "feature_dtype": str(self.feature_dtype).removeprefix("torch."),
            "prompt_id": self.prompt_builder.prompt_id,
            "prompt_hash": self.prompt_builder.prompt_hash,
        }

    def render_prompts(self, tasks: Sequence[str | PromptFields]) -> list[str]:
        return [self.prompt_builder.render(task, training=self.training) for task in tasks]

    def _as_views(self, images: Tensor | Sequence, batch_size: int) -> list[list[Tensor]]:
        """Normalise the accepted image layouts to ``batch_size`` lists of (3, H, W) uint8 views."""
        if isinstance(images, Tensor):
            if images.ndim == 4:  # (B, C, H, W): one view per sample
                images = images.unsqueeze(1)
            if images.ndim != 5:
                raise ValueError(
                    f"Expected Cerebrum images shaped (B, C, H, W) or (B, V, C, H, W), got {tuple(images.shape)}."
                )
            samples = [list(sample) for sample in images]
        else:
            samples = [list(sample) if isinstance(sample, list | tuple) else [sample] for sample in images]
        if len(samples) != batch_size:
            raise ValueError(
                f"The Cerebrum got {len(samples)} image samples but {batch_size} instructions; pass one "
                "instruction per sample (images (B, ...) with a list of B task strings)."
            )
        return [[self._prepare_view(view) for view in views] for views in samples]

    def _prepare_view(self, view: Tensor) -> Tensor:
        if not isinstance(view, Tensor) or view.ndim != 3 or view.shape[0] != 3:
            shape = tuple(view.shape) if isinstance(view, Tensor) else type(view).__name__
            raise ValueError(f"Expected each Cerebrum view as a (3, H, W) tensor, got {shape}.")
        view = view.detach().to("cpu")
        if view.dtype == torch.uint8:
            view = view.float() / 255.0
        elif not torch.isfinite(view).all():
            raise ValueError("Cerebrum images contain NaN or inf values.")
        if tuple(view.shape[-2:]) != self.image_size:
            view = F.interpolate(view[None].float(), size=self.image_size, mode="bilinear", antialias=True)[0]
        # The processor rescales by 1/255, so hand it uint8 pixels.
        return (view.clamp(0.0, 1.0) * 255.0).round().to(torch.uint8)

    @torch.no_grad()
    def forward(
        self,
        images: Tensor | Sequence,
        tasks: Sequence[str | PromptFields],
        prompts: Sequence[str] | None = None,
    ) -> CerebrumFeatures:
        """Hidden states of the selected layers for a batch of (image views, instruction).

        Args:
            images: (B, C, H, W) or (B, V, C, H, W), float in [0, 1] or uint8, or a list of B tensors /
                lists of (C, H, W) views. Every view is resized to ``image_size``.
            tasks: B instruction strings, or `PromptFields` when the dataset carries the JSON fields.
            prompts: B already rendered prompts (Stage A renders seeded variants itself); ``tasks`` is then unused.
        """
        if isinstance(tasks, str):
            raise TypeError("Pass the instructions as a list of strings (one per sample), not a single str.")
        views = self._as_views(images, len(tasks))
        prompts = self.render_prompts(tasks) if prompts is None else list(prompts)
        texts = [
            self.processor.apply_chat_template(
                [
                    {
                        "role": "user",
                        "content": [{"type": "image"}] * len(sample) + [{"type": "text", "text": p}],
                    }
                ],
                add_generation_prompt=True,
                tokenize=False,
            )
            for sample, p in zip(views, prompts, strict=True)
        ]
        flat_views = [view for sample in views for view in sample]
        inputs = self.processor(text=texts, images=flat_views, return_tensors="pt", padding=True)
        device = next(self.vlm.parameters()).device
        inputs = {k: v.to(device) if isinstance(v, Tensor) else v for k, v in inputs.items()}
        outputs = self.vlm(**inputs, output_hidden_states=True, use_cache=False, logits_to_keep=1)
        hidden_states = [outputs.hidden_states[i].to(self.feature_dtype) for i in self.layer_indices]
        return CerebrumFeatures(
            hidden_states=hidden_states,  # each (B, T, d)
            attention_mask=inputs["attention_mask"].bool(),  # (B, T)
            layer_indices=self.layer_indices,
            prompts=prompts,
        )
