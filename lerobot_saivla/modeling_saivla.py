"""The `saivla` policy: frozen Cerebrum → Pons → Cerebellum / ParaCAT → executor (paper §Method).

Training (`forward`): the batch's action chunk (B, K, D) is turned into ternary labels by the error-feedback
tokenizer, anchored on the measured state; the Cerebrum's multi-layer features of the current frame go through
the Pons into Nc context tokens; the Cerebellum decodes (B, K, D, 3) logits; the loss is the ParaCAT loss.

Inference (`select_action`): execute-and-reuse. One Cerebellum forward yields K steps; the executor runs the first
`n_action_steps` of them in order (hysteresis, EMA, entropy cap, temperature; the paper: all K) before the next
forward, as LeRobot's chunking policies do; the Cerebrum runs once every N chunks and its context tokens are reused
in between, so it runs every N · n_action_steps control steps — the cadence the Stage-A cache is built at
(`cache.identity.cadence_frames`) and the compute-aware evaluation's f_fwd assumes; `reset()` clears all of it.

Neither the frozen Cerebrum nor a frozen text encoder is a registered submodule: their weights are never written
into the policy checkpoint (they load from their own ids), but they follow the policy's device moves.
"""

from __future__ import annotations

import json
import logging
import math
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path

import torch
import torch.nn.functional as F
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE
from torch import Tensor, nn

from lerobot_saivla.cache.identity import (
    cache_identity,
    cadence_frames,
    identity_differences,
)
from lerobot_saivla.cache.store import CacheError, CacheReader
from lerobot_saivla.calibration import calibrate_config, state_denormalization
from lerobot_saivla.cerebellum import Cerebellum, CerebellumTextEncoder
from lerobot_saivla.cerebrum.model import FrozenCerebrum
from lerobot_saivla.cerebrum.prompts import prompt_fields_for
from lerobot_saivla.checkpoint import HUB_DOWNLOAD_KWARGS, resolve_checkpoint
from lerobot_saivla.configuration_saivla import SaiVLAConfig
from lerobot_saivla.estimator import (
    ObjectInHandTracker,
    end_effector_hands,
    estimator_from_spec,
    physical_estimate,
)
from lerobot_saivla.executor import ExecutorConfig, TernaryExecutor
from lerobot_saivla.loss import paracat_loss
from lerobot_saivla.model_card import render_model_card, train_command_from_config
from lerobot_saivla.pons import PonsAdapter
from lerobot_saivla.robot.model import ACTION_DIM, EE_ACTION_DIM, ENVIRONMENT_STATE_NAMES
from lerobot_saivla.roi import ROI_CONFIDENCE_KEY, ROI_KEYS
from lerobot_saivla.schedule import ContextSchedule
from lerobot_saivla.tokenizer import TernaryActionTokenizer, TernaryCalibration
from lerobot_saivla.utils.dataset import dataset_fingerprint, fingerprint_differences
from lerobot_saivla.utils.validation import check_finite

logger = logging.getLogger(__name__)

TASK = "task"
INDEX = "index"  # global frame index: LeRobot's preprocessor keeps it (it drops frame_index)
ACTION_IS_PAD = "action_is_pad"
OBJECT_POSITION = slice(ENVIRONMENT_STATE_NAMES.index("object_x"), ENVIRONMENT_STATE_NAMES.index("object_z") + 1)
GOAL_POSITION = slice(ENVIRONMENT_STATE_NAMES.index("goal_x"), ENVIRONMENT_STATE_NAMES.index("goal_z") + 1)
OBJECT_POSITION_DIMS = GOAL_OFFSET_DIMS = 3  # (x, y, z): the probe's target, and goal − object
OBJECT_POSITION_UNIT_M = 0.1  # the auxiliary probe's target and the goal offset are in decimetres (order 1)


def _stored_trust_remote_code(folder: Path) -> bool:
    return bool(json.loads((Path(folder) / "config.json").read_text()).get("cerebrum_trust_remote_code"))


def executor_config(config: SaiVLAConfig, conservative: bool = False) -> ExecutorConfig:
    """A policy config's inference settings for the `TernaryExecutor`; ``conservative``: the low-ROI-confidence
    fallback (higher τ, stronger hysteresis and EMA; paper §ROI)."""
    if config.ema_alpha is None:
        raise ValueError(
            "`ema_alpha` is unset (None: chosen from the action's kinds at calibration). Calibrate the config first "
            "(`lerobot_saivla.calibration.calibrate_config`; building the policy does it), or set ema_alpha."
        )
    return ExecutorConfig(
        temperature=config.conservative_temperature if conservative else config.temperature_end,
        hysteresis_up=config.conservative_hysteresis if conservative else config.hysteresis_up,
        hysteresis_down=config.conservative_hysteresis if conservative else config.hysteresis_down,
        return_to_zero_margin=config.return_to_zero_margin,
        ema_alpha=config.conservative_ema_alpha if conservative else config.ema_alpha,
        entropy_cap=config.entropy_cap,
        reanchor_tolerance=config.reanchor_tolerance,
        gripper_reanchor_tolerance=config.gripper_reanchor_tolerance,
        restart_ema=config.restart_ema,
        reanchor_steps=config.reanchor_steps,
        delta_actions=config.delta_actions,
        decoding=config.decoding,
        steps_per_chunk=config.n_action_steps,
    )


def executor_target_bounds(config: SaiVLAConfig, calibration) -> tuple[Tensor, Tensor] | None:
    """The executor's anti-windup bounds: (low, high) (D,) with the grippers' range in the training data and ±inf
    elsewhere, or None (``clamp_gripper_targets`` off, delta mode, or a calibration without the range)."""
    if not config.clamp_gripper_targets or config.delta_actions or calibration.action_min is None:
        return None
    gripper = torch.tensor([kind == "gripper" for kind in calibration.dim_kinds])  # (D,)
    if not bool(gripper.any()):
        return None
    inf = torch.full(gripper.shape, math.inf, dtype=torch.float64)
    low = torch.where(gripper, torch.tensor(calibration.action_min, dtype=torch.float64), -inf)  # (D,)
    high = torch.where(gripper, torch.tensor(calibration.action_max, dtype=torch.float64), inf)  # (D,)
    return low, high


def _dataset_identity(dataset_meta) -> tuple[str, str, dict] | None:
    """(repo id, root, `dataset_fingerprint`) of the training dataset, or None (no metadata: inference, tests)."""
    if dataset_meta is None or getattr(dataset_meta, "episodes", None) is None:
        return None
    return str(dataset_meta.repo_id), str(dataset_meta.root), dataset_fingerprint(dataset_meta)


FRESH_ON_WARM_START = ("cerebellum.visual_probe.", "cerebellum.query_conditioning.")
"""Modules an option adds whose own initialisation is function-preserving (the probe never acts; the queries' state
MLP ends in a zero layer): a warm start over a checkpoint without them keeps their initial tensors."""


class SaiVLAPolicy(PreTrainedPolicy):
    """SaiVLA-0 (Cerebrum / Pons / Cerebellum with ParaCAT) for LeRobot."""

    config_class = SaiVLAConfig
    name = "saivla"

    def __init__(
        self,
        config: SaiVLAConfig,
        dataset_stats: dict[str, dict[str, Tensor]] | None = None,
        dataset_meta=None,
        **kwargs,
    ) -> None:
        super().__init__(config)
        config.validate_features()
        self.config = config
        self.action_dim = int(config.action_feature.shape[0])
        self.image_keys = list(config.image_features)
        self.cerebrum_image_keys = list(config.cerebrum_image_keys or self.image_keys[:1])
        unknown = [key for key in self.cerebrum_image_keys if key not in config.image_features]
        if unknown:
            raise ValueError(f"cerebrum_image_keys {unknown} are not camera inputs; cameras: {self.image_keys}.")
        state = config.robot_state_feature
        self.state_dim = int(state.shape[0]) if state is not None else 0
        env_state = config.env_state_feature  # privileged object state (e.g. the sim's object pose), optional
        self.env_state_dim = int(env_state.shape[0]) if env_state is not None else 0
        estimator = config.environment_state_estimator  # or the same state read from a camera
        if estimator is not None:
            if estimator["image_key"] not in config.image_features:
                raise ValueError(
                    f"environment_state_estimator reads the camera {estimator['image_key']!r}, which is not an input "
                    f"of this policy; cameras: {self.image_keys}."
                )
            self.env_state_dim = int(estimator["out_dim"])
            if config.estimator_goal_hold_chunks and self.env_state_dim != len(ENVIRONMENT_STATE_NAMES):
                raise ValueError(
                    f"estimator_goal_hold_chunks holds the goal of the sim's layout {ENVIRONMENT_STATE_NAMES}; this "
                    f"estimator reads {self.env_state_dim} values. Set it to 0."
                )
            if config.estimator_track_object_in_hand and (
                self.env_state_dim != len(ENVIRONMENT_STATE_NAMES) or self.state_dim != EE_ACTION_DIM
            ):
                raise ValueError(
                    "estimator_track_object_in_hand carries the sim's object (environment state "
                    f"{ENVIRONMENT_STATE_NAMES}) with the grasp centres of the end-effector state ({EE_ACTION_DIM} "
                    f"values); this policy reads {self.env_state_dim} and {self.state_dim}. Set it to false."
                )
        if config.env_state_goal_offset and self.env_state_dim < len(ENVIRONMENT_STATE_NAMES):
            raise ValueError(
                f"env_state_goal_offset reads the object and goal positions of '{OBS_ENV_STATE}' in the sim's layout "
                f"{ENVIRONMENT_STATE_NAMES} ({len(ENVIRONMENT_STATE_NAMES)} values); this dataset's has "
                f"{self.env_state_dim}. Record it with `saivla generate --environment-state`, or turn the offset off."
            )
        if not config.delta_actions and self.state_dim != self.action_dim:
            raise ValueError(
                f"Absolute actions are tokenized relative to the measured state, so '{OBS_STATE}' must have the "
                f"action's width {self.action_dim}; got state width {self.state_dim}. For datasets whose actions "
                "are per-step deltas, set --policy.delta_actions=true."
            )

        calibrate_config(config, dataset_meta)  # what the policy learns from its dataset, where still unset
        calibration = TernaryCalibration.from_dict(config.tokenizer_calibration)
        if calibration.action_dim != self.action_dim:
            raise ValueError(
                f"tokenizer_calibration is for {calibration.action_dim} action dims, the policy has {self.action_dim}."
            )
        self.tokenizer = TernaryActionTokenizer(calibration)
        self.register_buffer("class_weights", torch.tensor(calibration.class_weights, dtype=torch.float32))
        self.register_buffer("optimizer_step", torch.zeros((), dtype=torch.long))  # τ schedule, survives resume
        # The environment-state estimator (frozen: its weights come with the checkpoint, `saivla attach-estimator`)
        # and its output's normalization in physical units.
        self.state_estimator = estimator_from_spec(estimator).requires_grad_(False) if estimator else None
        if estimator is not None:
            self.register_buffer("estimator_mean", torch.zeros(self.env_state_dim))
            self.register_buffer("estimator_std", torch.ones(self.env_state_dim))
        # Undo the preprocessor's state normalization: the tokenizer and the executor work in physical units.
        for name, tensor in self._denormalization_buffers(dataset_stats).items():
            self.register_buffer(name, tensor)
        self.use_roi = self._roi_usable()
        # The Stage-A cache is opened on the first batch that carries dataset frame indices (`use_cache`), and
        # refused if it was built on another version of the training dataset than `dataset_meta`'s.
        self._cache: CacheReader | None = None
        self._dataset = _dataset_identity(dataset_meta)
        self._cache_interval: int | None = None
        self._live_features = False  # `use_cache(False)`: never open the cache
        n_cerebrum_layers = len(config.cerebrum_layer_indices or config.cerebrum_layer_fractions)
        self.pons = PonsAdapter(
            [config.cerebrum_hidden_size] * n_cerebrum_layers,
            config.dim_model,
            config.pons_num_context_tokens,
            config.n_heads,
            config.dropout,
            attention_dropout=config.attention_dropout,
        )
        text_encoder = CerebellumTextEncoder(
            config.text_encoder_id, frozen=config.freeze_text_encoder, max_length=config.text_max_length
        )
        self.cerebellum = Cerebellum(
            action_dim=self.action_dim,
            chunk_size=config.chunk_size,
            state_dim=self.state_dim,
            num_views=len(self.image_keys),
            dim_model=config.dim_model,
            n_heads=config.n_heads,
            n_layers=config.n_layers,
            dim_feedforward=config.dim_feedforward,
            dropout=config.dropout,
            image_size=config.image_size,
            patch_size=config.patch_size,
            vision_dim=config.vision_dim,
            vision_layers=config.vision_layers,
            vision_heads=config.vision_heads,
            text_dim=text_encoder.hidden_size,
            attention_dropout=config.attention_dropout,
            num_rois=2 if self.use_roi else 0,
            env_state_dim=self.env_state_dim + (GOAL_OFFSET_DIMS if config.env_state_goal_offset else 0),
            query_layout=config.action_query_layout,
            probe_dim=OBJECT_POSITION_DIMS if config.aux_object_position_weight > 0 else 0,
            query_conditioning=config.query_state_conditioning,
        )
        # Frozen helpers live outside the module tree (not in state_dict); see `_apply` and `train`.
        self._frozen: dict[str, nn.Module] = {}
        if config.freeze_text_encoder:
            self._frozen["text_encoder"] = text_encoder
        else:
            self.text_encoder_trainable = text_encoder
        self.executor = self.new_executor(conservative_fallback=True)  # the running one (`select_action`)
        self.cerebrum_calls = 0
        self._schedule: ContextSchedule | None = None
        self.reset()

    # Construction helpers.

    def _roi_usable(self) -> bool:
        """Wrist ROIs are on when asked for, the main camera is calibrated (`calibrate_config`) and the state is the
        bimanual sim's, 16-D joints (forward kinematics) or 14-D end-effector poses (their positions); otherwise off,
        logged."""
        config = self.config
        if not config.use_roi:
            return False
        if config.roi_calibration is None or self.state_dim not in (ACTION_DIM, EE_ACTION_DIM):
            logger.info(
                "SaiVLA: wrist ROIs are off (no main-camera calibration in the dataset meta, or a state other than "
                "the bimanual sim's 16-D joint or 14-D end-effector one); the policy uses the main view only."
            )
            return False
        return True

    @property
    def cache(self) -> CacheReader | None:
        """The Stage-A cache the Cerebrum features come from, or None (live Cerebrum)."""
        return self._cache

    def use_cache(self, enabled: bool = True) -> CacheReader | None:
        """Take the Cerebrum features of frames that carry their dataset index from the config's Stage-A cache
        (``enabled``; opened and checked against this policy's Cerebrum configuration, a `CacheError` otherwise), or
        compute them live (``enabled=False``). Training opens the cache by itself on its first batch."""
        self._live_features = not enabled
        self._cache = self._open_cache() if enabled else None
        return self._cache

    def _open_cache(self) -> CacheReader:
        """The Stage-A cache, after checking it was built on this version of the training dataset (its fingerprint)
        and for exactly this Cerebrum configuration."""
        config = self.config
        if not config.cerebrum_cache:
            raise CacheError("This policy has no Stage-A cache configured (--policy.cerebrum_cache=<dir>).")
        reader = CacheReader(config.cerebrum_cache, max_episodes=config.cerebrum_cache_max_episodes)
        if self._dataset is not None:  # first: another dataset version explains any other difference
            name, root, fingerprint = self._dataset
            stale = fingerprint_differences(reader.manifest.get("dataset_fingerprint"), fingerprint)
            if stale:
                raise CacheError(
                    f"The Stage-A cache {config.cerebrum_cache} was built on another version of the dataset than "
                    f"the one training reads ({name} at {root}; the cache was built on "
                    f"{reader.manifest.get('dataset_id')!r}): " + "; ".join(stale) + ". An edited dataset "
                    "(e.g. lerobot-edit-dataset) needs its own cache: `saivla cache build --dataset-root "
                    f"{root} --output <new cache dir> --config <this policy's config>`, then "
                    "--policy.cerebrum_cache=<new cache dir>."
                )
        cached = reader.identity
        expected = cache_identity(config, self.cerebrum_image_keys, every_frame=cached["cadence"]["every_frame"])
        if cached["cadence"]["every_frame"]:  # an every-frame cache serves any cadence: staleness is re-applied
            expected["cadence"] = cached["cadence"]
        differences = identity_differences(cached, expected)
        if differences:
            raise CacheError(
                f"The Stage-A cache {config.cerebrum_cache} was built for another Cerebrum configuration; rebuild it "
                "with `saivla cache build` for this policy, or set the policy options to match:\n  "
                + "\n  ".join(differences)
            )
        self._cache_interval = cadence_frames(config) if cached["cadence"]["every_frame"] else None
        return reader

    @property
    def text_encoder(self) -> CerebellumTextEncoder:
        if "text_encoder" in self._frozen:
            return self._frozen["text_encoder"]
        return self.text_encoder_trainable

    @property
    def cerebrum(self) -> FrozenCerebrum:
        """The frozen Cerebrum, built on first use (a cache-driven run never builds it)."""
        if "cerebrum" not in self._frozen:
            config = self.config
            cerebrum = FrozenCerebrum.from_policy_config(config)
            if cerebrum.hidden_size != config.cerebrum_hidden_size:
                raise ValueError(
                    f"The Cerebrum {config.cerebrum_model_id!r} has hidden size {cerebrum.hidden_size}, but this "
                    f"policy's Pons was built for {config.cerebrum_hidden_size}."
                )
            cerebrum.to(self.state_shift.device).train(self.training)
            self._frozen["cerebrum"] = cerebrum
        return self._frozen["cerebrum"]

    def set_cerebrum(self, cerebrum: nn.Module) -> None:
        """Replace the frozen Cerebrum (e.g. by a wrapper that injects a deployment's latency) with a module of the
        same interface: ``(views, tasks)`` → features with this policy's hidden size. Like the original, it stays
        out of the state dict."""
        hidden_size = getattr(cerebrum, "hidden_size", None)
        if hidden_size != self.config.cerebrum_hidden_size:
            raise ValueError(
                f"The replacement Cerebrum has hidden size {hidden_size}; this policy's Pons was built for "
                f"{self.config.cerebrum_hidden_size}. Wrap or pass a Cerebrum of that size."
            )
        self._frozen["cerebrum"] = cerebrum

    def _apply(self, fn, recurse=True):
        super()._apply(fn, recurse)
        for module in getattr(self, "_frozen", {}).values():
            module._apply(fn, recurse)
        return self

    def train(self, mode: bool = True) -> SaiVLAPolicy:
        super().train(mode)
        if getattr(self, "state_estimator", None) is not None:
            self.state_estimator.eval()  # frozen, like the Cerebrum
        for module in getattr(self, "_frozen", {}).values():
            module.train(mode)
        return self

    # LeRobot policy API.

    @classmethod
    def from_pretrained(
        cls,
        pretrained_name_or_path: str | Path,
        *,
        config: SaiVLAConfig | None = None,
        revision: str | None = None,
        strict: bool = True,
        **kwargs,
    ) -> SaiVLAPolicy:
        """Load a checkpoint folder or Hub repo id (``revision``: branch, tag or commit), strictly: every tensor
        of the architecture must be in `model.safetensors` (LeRobot's default, ``strict=False``, would leave
        missing ones randomly initialised). Safetensors only; a missing file or a config whose shapes do not fit
        the weights raises a `CheckpointError` / `ValueError` that says so. The frozen Cerebrum is not loaded here:
        it is fetched by its own id on the first live Cerebrum call, so a cache-driven evaluation never needs it."""
        hub_kwargs = {k: kwargs.pop(k) for k in HUB_DOWNLOAD_KWARGS if k in kwargs}
        for unused in ("proxies", "resume_download"):
            kwargs.pop(unused, None)
        folder = resolve_checkpoint(pretrained_name_or_path, revision, processors=False, **hub_kwargs)
        if config is None:
            config = SaiVLAConfig.from_pretrained(folder)
        if config.cerebrum_trust_remote_code and _stored_trust_remote_code(folder):
            raise ValueError(
                f"{pretrained_name_or_path}/config.json sets cerebrum_trust_remote_code=true. A checkpoint cannot "
                "turn on remote code execution for you (saivla saves it as false). Remove the field from the "
                "config, or load the config yourself and set `cerebrum_trust_remote_code=True` on it if you trust "
                f"the Cerebrum repository {config.cerebrum_model_id!r}."
            )
        policy = super().from_pretrained(folder, config=config, strict=strict, **kwargs)
        policy._buffers_follow_the_data(kwargs.get("dataset_stats"))
        return policy

    def _buffers_follow_the_data(self, dataset_stats: dict | None) -> None:
        """After loading a checkpoint's tensors: the buffers that are the dataset's, not learned, follow the config's
        tokenizer calibration (recalibrated when fine-tuning on another dataset, `calibration.calibrate_config`) and,
        when LeRobot passes statistics (lerobot-train), the ones its normalizer uses: on a fine-tune the new
        dataset's, so the state the tokenizer anchors on is the measured one."""
        self.class_weights.copy_(torch.tensor(self.tokenizer.calibration.class_weights, dtype=torch.float32))
        if dataset_stats is not None:
            for name, tensor in self._denormalization_buffers(dataset_stats).items():
                if name.startswith("env_state_") and OBS_ENV_STATE not in dataset_stats:
                    continue  # an estimator's policy fine-tuned on a dataset without the state: keep its own
                getattr(self, name).copy_(tensor)

    def _denormalization_buffers(self, dataset_stats: dict | None) -> dict[str, Tensor]:
        """The buffers that undo the preprocessor's normalization (`calibration.state_denormalization`): the robot
        state's, and with `env_state_goal_offset` the environment state's (the offset is taken in metres) or with an
        `environment_state_estimator` (the estimate, in metres, is normalized as the preprocessor would the state)."""
        shift, scale = state_denormalization(self.config, dataset_stats, self.state_dim)
        buffers = {"state_shift": shift, "state_scale": scale}
        if self.config.env_state_goal_offset or self.config.environment_state_estimator is not None:
            shift, scale = state_denormalization(self.config, dataset_stats, self.env_state_dim, OBS_ENV_STATE, "ENV")
            buffers |= {"env_state_shift": shift, "env_state_scale": scale}
        return buffers

    @classmethod
    def _load_as_safetensor(cls, model, model_file: str, map_location: str, strict: bool):
        try:
            grown = model._grown_state_dict(model_file, map_location)
            if grown is not None:  # a warm start that turns on an additive option: load the grown tensors
                model.load_state_dict(grown, strict=strict)
                return model
            return super()._load_as_safetensor(model, model_file, map_location, strict)
        except RuntimeError as error:  # size mismatch / missing or unexpected keys
            problems = [line.strip() for line in str(error).splitlines()[1:] if line.strip()] or [str(error)]
            more = f" (and {len(problems) - 3} more)" if len(problems) > 3 else ""
            raise ValueError(
                f"The weights in {model_file} do not fit the architecture its config.json describes (edited config, "
                f"or config and weights from different checkpoints): {'; '.join(problems[:3])}{more}."
            ) from error

    def _grown_state_dict(self, model_file: str, map_location: str) -> dict[str, Tensor] | None:
        """The stored tensors grown, function-preserving, to this policy's options when it turns on one the checkpoint
        was trained without (a warm start through `--policy.path`): `env_state_goal_offset` appends zero columns to
        the environment-state projection (the new input starts unread), `aux_object_position_weight` keeps the new
        probe's initialisation (it never acts), `query_state_conditioning` keeps the new MLP's (its last layer is zero).
        None when the checkpoint already fits (the plain strict load)."""
        from safetensors import safe_open

        own = self.state_dict()
        device = "cpu" if str(map_location) in ("cpu", "mps") else str(map_location)
        with safe_open(model_file, framework="pt", device=device) as stored_file:
            names = set(stored_file.keys())
            projection = "cerebellum.env_state_projection.weight"
            widen = (
                self.config.env_state_goal_offset
                and projection in names
                and stored_file.get_slice(projection).get_shape()[1] + GOAL_OFFSET_DIMS == own[projection].shape[1]
            )
            fresh = [name for name in own if name.startswith(FRESH_ON_WARM_START) and name not in names]
            if not widen and not fresh:
                return None
            stored = {name: stored_file.get_tensor(name) for name in names}
        if widen:
            weight = stored[projection]
            stored[projection] = torch.cat([weight, weight.new_zeros(weight.shape[0], GOAL_OFFSET_DIMS)], dim=1)
            for name in ("env_state_shift", "env_state_scale"):
                stored.setdefault(name, own[name])  # the dataset's; `_buffers_follow_the_data` sets them
        for name in fresh:
            stored[name] = own[name]
        grown = [projection] if widen else []
        grown += [module.rstrip(".") for module in FRESH_ON_WARM_START if any(n.startswith(module) for n in fresh)]
        logger.info("Warm start: grew %s to this config's options (function-preserving).", ", ".join(grown))
        return stored

    def generate_model_card(
        self,
        dataset_repo_id: str,
        model_type: str,
        license: str | None,
        tags: list[str] | None,
        cfg=None,
        dataset_meta=None,
    ):
        """Our model card (`hub_cards/saivla_model_card.md`) for `push_model_to_hub`; renders offline. The training
        command is the running `lerobot-train` command line (else rebuilt from ``cfg``)."""
        command = None
        if Path(sys.argv[0]).name in ("lerobot-train", "lerobot_train.py"):
            command = shlex.join(["lerobot-train", *sys.argv[1:]])
        elif cfg is not None:
            command = train_command_from_config(
                {"dataset": {"repo_id": dataset_repo_id}, "steps": cfg.steps, "batch_size": cfg.batch_size}
            )
        return render_model_card(self.config, dataset_repo_id, license=license, tags=tags, training_command=command)

    def get_optim_params(self) -> list[nn.Parameter]:
        return [p for p in self.parameters() if p.requires_grad]

    @property
    def context_schedule(self) -> ContextSchedule:
        """When the Cerebrum runs: once every `cerebrum_interval · n_action_steps` control steps, synchronously or
        (``async_cerebrum``) in a background thread (`lerobot_saivla.schedule`)."""
        period = self.config.cerebrum_interval * self.config.n_action_steps
        if self._schedule is None or (self._schedule.period, self._schedule.asynchronous) != (
            period,
            self.config.async_cerebrum,
        ):  # built lazily, and again after the config's schedule fields changed
            self._schedule = ContextSchedule(period, asynchronous=self.config.async_cerebrum)
        return self._schedule

    @context_schedule.setter
    def context_schedule(self, schedule: ContextSchedule) -> None:
        """Use another schedule (e.g. one with its own background executor); its period and mode must be the
        config's, or the next access rebuilds the config's schedule."""
        self._schedule = schedule

    def reset(self) -> None:
        """Clear per-episode state: executor memory, reused context, Cerebrum cadence (forces a Cerebrum call)."""
        self.executor.reset()
        self.context_schedule.reset()
        self._control_step = 0  # control steps executed since reset
        self._held_goal: Tensor | None = None  # (B, 3) m, the estimated goal averaged over the first chunks
        self._goal_readings = 0
        self._goal_read_at: int | None = None  # the control step of the last reading (one per chunk)
        self._object_tracker = ObjectInHandTracker()  # estimator_track_object_in_hand: the object in a hand
        self._tracked_object: Tensor | None = None  # (B, 3) m, its position at the last chunk's start
        self._tracked_at: int | None = None

    def set_roi_confidence(self, confidence: Tensor) -> Tensor:
        """(B, R) confidences of the wrist ROIs for the current frame (`lerobot_saivla.roi.roi_confidence`).
        Samples whose lowest ROI confidence is below `roi_confidence_threshold` fall back to conservative
        decoding until their confidence returns (paper §ROI). Returns the (B,) conservative mask."""
        confidence = torch.as_tensor(confidence, dtype=torch.float32)
        if confidence.ndim != 2:
            raise ValueError(f"ROI confidence must be (B, R) in [0, 1], got shape {tuple(confidence.shape)}.")
        mask = confidence.min(dim=1).values < self.config.roi_confidence_threshold  # (B,)
        self.executor.set_conservative(mask)
        return mask

    def update(self) -> None:
        """Called by lerobot-train after each optimizer step: advances the temperature schedule."""
        self.optimizer_step += 1

    @property
    def training_temperature(self) -> float:
        """τ annealed linearly from `temperature_start` to `temperature_end` over `temperature_anneal_steps`."""
        config = self.config
        progress = min(1.0, float(self.optimizer_step) / config.temperature_anneal_steps)
        return config.temperature_start + (config.temperature_end - config.temperature_start) * progress

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        """Args:
        batch: `observation.images.<cam>` (B, 3, H, W) in [0, 1], `observation.state` (B, S) normalized,
            `action` (B, K, D) in physical units, `action_is_pad` (B, K), `task` (B strings).
        """
        batch = dict(batch)
        self._validate_observation(batch)
        actions = batch.get(ACTION)
        expected = (self.config.chunk_size, self.action_dim)
        if actions is None or actions.ndim != 3 or tuple(actions.shape[1:]) != expected:
            got = None if actions is None else tuple(actions.shape)
            raise ValueError(f"'{ACTION}' must be (B, {expected[0]}, {expected[1]}), got {got}.")
        check_finite(ACTION, actions)
        action_is_pad = batch.get(ACTION_IS_PAD)

        anchor = None if self.config.delta_actions else self.physical_state(batch)
        targets = self.tokenizer.encode(actions, anchor, action_is_pad)
        probe = self.config.aux_object_position_weight > 0
        logits = self.chunk_logits(batch, self.context_tokens(batch), probe=probe)
        if probe:
            logits, object_position = logits  # (B, K, D, 3), (B, 3) in decimetres
        output = paracat_loss(
            logits,
            targets.labels,
            class_weights=self.class_weights,
            frame_weights=targets.frame_weights,
            action_is_pad=action_is_pad,
            temperature=self.training_temperature,
            label_smoothing=self.config.label_smoothing,
            entropy_weight=self.config.entropy_weight,
            temporal_kl_weight=self.config.temporal_kl_weight,
            label_window=self.config.label_window,
        )
        info = {
            "cross_entropy": output.cross_entropy.item(),
            "entropy": output.entropy.item(),
            "temporal_kl": output.temporal_kl.item(),
            "temperature": self.training_temperature,
            **output.stats,
        }
        loss = output.loss
        if probe:
            target = self._object_position_target(batch)  # (B, 3) dm
            probe_loss = F.mse_loss(object_position, target)
            loss = loss + self.config.aux_object_position_weight * probe_loss
            info["object_position_loss"] = probe_loss.item()
            info["object_position_error_cm"] = (object_position - target).norm(dim=-1).mean().item() * 10.0
        return loss, info

    def _object_position_target(self, batch: dict[str, Tensor]) -> Tensor:
        """(B, 3) the object's position in decimetres, the auxiliary probe's target (`aux_object_position_weight`),
        from the batch's un-normalized ``observation.environment_state`` (not a policy input)."""
        env_state = batch.get(OBS_ENV_STATE)
        if env_state is None or env_state.ndim != 2 or env_state.shape[1] < OBJECT_POSITION.stop:
            got = None if env_state is None else tuple(env_state.shape)
            raise ValueError(
                f"aux_object_position_weight > 0 needs '{OBS_ENV_STATE}' (B, >= {OBJECT_POSITION_DIMS}; the object's "
                f"position first) in the training batch, got {got}. Train on a dataset recorded with "
                "--environment-state (saivla generate / saivla_sim), or set --policy.aux_object_position_weight=0."
            )
        check_finite(OBS_ENV_STATE, env_state)
        return env_state[:, OBJECT_POSITION].float() / OBJECT_POSITION_UNIT_M

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """(B, K, D) absolute targets (or deltas in delta mode) decoded from one forward, without touching the
        running executor's state."""
        batch = dict(batch)
        self._validate_observation(batch)
        logits = self.chunk_logits(batch, self.context_tokens(batch))
        measured = None if self.config.delta_actions else self.physical_state(batch)
        return self.new_executor().rollout_chunk(logits, measured)

    def new_executor(self, conservative_fallback: bool = False) -> TernaryExecutor:
        """A `TernaryExecutor` with this policy's inference settings and the loss's class weights (buffer);
        ``conservative_fallback`` adds the low-ROI-confidence settings, as the running executor has. A fresh one
        decodes a chunk aside (`predict_action_chunk`) or drives RL rollouts as deployed."""
        return TernaryExecutor(
            self.tokenizer.step.to(self.class_weights.device),
            executor_config(self.config),
            conservative=executor_config(self.config, conservative=True) if conservative_fallback else None,
            dim_kinds=self.tokenizer.calibration.dim_kinds,
            class_weights=self.class_weights,
            target_bounds=executor_target_bounds(self.config, self.tokenizer.calibration),
        )

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """(B, D) the next action. A new chunk is decoded once `n_action_steps` steps of the last one are executed;
        the Cerebrum runs on the first chunk after `reset()` and then once every `cerebrum_interval` chunks."""
        batch = dict(batch)
        if self.executor.needs_chunk:
            self.start_chunk(batch, self._control_step)
        else:
            self._validate_observation(batch)
            if self.config.estimator_track_object_in_hand:  # the hands move between readings: follow them
                centres, openings, axes = end_effector_hands(self.physical_state(batch))
                self._object_tracker.update(centres, openings, closing_axes=axes)
        self._control_step += 1
        return self.executor.step()

    def start_chunk(self, batch: dict[str, Tensor], step: int) -> None:
        """Decode the chunk that starts at control step ``step`` into the running executor: the context from the
        schedule (a Cerebrum call when one is due), conservative decoding where the ROIs are unsure (paper §ROI),
        one Cerebellum forward, the executor anchored on the measured state."""
        self._validate_observation(batch)
        context = self.context_schedule.context(step, lambda: self._context_in_background(batch))
        if self.use_roi:  # low-confidence ROIs: conservative decoding for this chunk (paper §ROI)
            self.set_roi_confidence(batch[ROI_CONFIDENCE_KEY])
        logits = self.chunk_logits(batch, context, running_episode=True)
        measured = None if self.config.delta_actions else self.physical_state(batch)
        self.executor.start_chunk(logits, measured)

    def _context_in_background(self, batch: dict[str, Tensor]) -> Tensor:
        with torch.no_grad():  # grad mode is per thread: the schedule may run this in its worker
            return self.context_tokens(batch)

    # Internals.

    def context_tokens(self, batch: dict[str, Tensor]) -> Tensor:
        """Cerebrum (frozen, float16 features; or their Stage-A cache, looked up by frame index) → Pons → C
        (B, Nc, d)."""
        device = batch[self.image_keys[0]].device
        if self._cache is None and self.config.cerebrum_cache and INDEX in batch and not self._live_features:
            # A checkpoint trained on a cache is evaluated elsewhere, where the cache folder may not exist: it is
            # then needed (and its absence a clear CacheError) only in training.
            if self.training or Path(self.config.cerebrum_cache).exists():
                self._cache = self._open_cache()
        if self._cache is not None and INDEX in batch:
            indices = batch[INDEX].reshape(-1).cpu()
            variants = None
            if self.training:  # augmented prompt variants are sampled in training, canonical otherwise
                variants = torch.randint(self._cache.num_variants(), (len(indices),)).tolist()
            hidden_states, mask = self._cache.features(indices, variants, self._cache_interval)
            return self.pons([h.to(device) for h in hidden_states], mask.to(device))
        views = torch.stack([batch[key] for key in self.cerebrum_image_keys], dim=1)  # (B, V_c, 3, H, W)
        tasks = [prompt_fields_for(task, self.config.prompt_fields) for task in _tasks(batch, views.shape[0])]
        features = self.cerebrum(views, tasks)
        self.cerebrum_calls += 1
        return self.pons(features.hidden_states, features.attention_mask.to(views.device))

    def chunk_logits(
        self,
        batch: dict[str, Tensor],
        context: Tensor,
        cerebellum: nn.Module | None = None,
        probe: bool = False,
        running_episode: bool = False,
    ) -> Tensor | tuple[Tensor, Tensor]:
        """(B, K, D, 3) logits of this policy's Cerebellum, or of another one with the same architecture (the frozen
        behaviour-cloning reference of Cerebellum-only RL); with ``probe``, also the visual probe's (B, 3) reading;
        ``running_episode``: a chunk of the running episode (`estimator_goal_hold_chunks`,
        `estimator_track_object_in_hand`)."""
        size = tuple(self.config.image_size)
        views = torch.stack(
            [
                batch[key]
                if tuple(batch[key].shape[-2:]) == size
                else nn.functional.interpolate(batch[key], size=size, mode="bilinear", antialias=True)
                for key in self.image_keys
            ],
            dim=1,
        )  # (B, V, 3, H, W): cameras of any size, resized to the ViT input
        text = self.text_encoder(_tasks(batch, views.shape[0]))
        state = batch[OBS_STATE] if self.state_dim else None
        env_state = self._env_state_input(batch, running_episode) if self.env_state_dim else None
        rois, confidence = self._rois(batch)
        return (cerebellum or self.cerebellum)(context, views, text, state, rois, confidence, env_state, probe=probe)

    def _env_state_input(self, batch: dict[str, Tensor], running_episode: bool = False) -> Tensor:
        """(B, E) the normalized environment state; with `env_state_goal_offset` (B, E + 3): and the goal relative to
        the object in decimetres, from the state in physical units. With an `environment_state_estimator`, the state
        is its reading of the camera, not the batch's (in a ``running_episode`` chunk, its goal the episode's held
        one with `estimator_goal_hold_chunks`, its object carried by the hand with
        `estimator_track_object_in_hand`)."""
        if self.state_estimator is None:
            env_state = batch[OBS_ENV_STATE]
        elif running_episode and (self.config.estimator_goal_hold_chunks or self.config.estimator_track_object_in_hand):
            physical = self.estimated_env_state(batch, normalized=False)
            if self.config.estimator_goal_hold_chunks:
                physical = self._hold_goal(physical)
            if self.config.estimator_track_object_in_hand:
                physical = self._track_object(batch, physical)
            env_state = self._normalize_env_state(physical)
        else:
            env_state = self.estimated_env_state(batch)
        if not self.config.env_state_goal_offset:
            return env_state
        physical = env_state * self.env_state_scale + self.env_state_shift  # (B, E) m
        offset = (physical[:, GOAL_POSITION] - physical[:, OBJECT_POSITION]) / OBJECT_POSITION_UNIT_M  # (B, 3) dm
        return torch.cat([env_state, offset], dim=-1)

    def estimated_env_state(self, batch: dict[str, Tensor], normalized: bool = True) -> Tensor:
        """(B, E) the environment state the `environment_state_estimator` reads from its camera (a preprocessed
        (B, 3, H, W) view in [0, 1], resized to the estimator's input), normalized as the preprocessor normalizes
        `observation.environment_state` (``normalized=False``: in physical units, m)."""
        spec = self.config.environment_state_estimator
        image, size = batch[spec["image_key"]], tuple(self.state_estimator.image_size)
        if tuple(image.shape[-2:]) != size:
            image = nn.functional.interpolate(image, size=size, mode="bilinear", antialias=True)
        physical = physical_estimate(
            self.state_estimator, image, self.estimator_mean, self.estimator_std, spec["unit_quaternion"]
        )  # (B, E) m
        return self._normalize_env_state(physical) if normalized else physical

    def _normalize_env_state(self, physical: Tensor) -> Tensor:
        """(B, E) the environment state in physical units → normalized as the preprocessor normalizes it."""
        return (physical - self.env_state_shift) / self.env_state_scale

    def _hold_goal(self, physical: Tensor) -> Tensor:
        """(B, E) the estimate with its goal replaced by the episode's: the running mean of the goals read on the
        first `estimator_goal_hold_chunks` chunks since `reset()`, then held (the goal does not move in an episode;
        once the object is carried, one view no longer shows where it started)."""
        goal = physical[:, GOAL_POSITION]  # (B, 3) m
        if self._held_goal is not None and self._held_goal.shape != goal.shape:
            raise ValueError(
                f"The episode's held goal is for a batch of {self._held_goal.shape[0]} environments; this chunk has "
                f"{goal.shape[0]}. Call policy.reset() when a new batch of episodes starts."
            )
        fresh_chunk = self._goal_read_at != self._control_step  # a second forward of a chunk (a FLOP count) reads none
        if fresh_chunk and self._goal_readings < self.config.estimator_goal_hold_chunks:
            self._goal_read_at = self._control_step
            self._goal_readings += 1
            held = goal if self._held_goal is None else self._held_goal
            self._held_goal = held + (goal - held) / self._goal_readings
        physical = physical.clone()
        physical[:, GOAL_POSITION] = self._held_goal
        return physical

    def _track_object(self, batch: dict[str, Tensor], physical: Tensor) -> Tensor:
        """(B, E) the estimate with its object position carried by the hand that holds it
        (`estimator_track_object_in_hand`); one tracker update per control step (a second forward of a chunk, the
        FLOP count's, reuses it)."""
        if self._tracked_at != self._control_step:
            self._tracked_at = self._control_step
            centres, openings, axes = end_effector_hands(self.physical_state(batch))
            self._tracked_object = self._object_tracker.update(centres, openings, physical[:, OBJECT_POSITION], axes)
        physical = physical.clone()
        physical[:, OBJECT_POSITION] = self._tracked_object.to(physical.dtype)
        return physical

    def _rois(self, batch: dict[str, Tensor]) -> tuple[Tensor | None, Tensor | None]:
        """(B, 2, 3, h, w) wrist-ROI crops at `roi_size` (the ViT tokenizes them on their own patch grid) and
        (B, 2) confidences, from the ROI step."""
        if not self.use_roi:
            return None, None
        missing = [key for key in (*ROI_KEYS, ROI_CONFIDENCE_KEY) if key not in batch]
        if missing:
            raise ValueError(
                f"This policy uses wrist ROIs but the batch lacks {missing}: run it with its own preprocessor "
                "(make_pre_post_processors with the checkpoint, which holds the 'saivla_roi' step)."
            )
        size = tuple(self.config.roi_size)
        crops = [
            batch[key] if tuple(batch[key].shape[-2:]) == size
            else nn.functional.interpolate(batch[key], size=size, mode="bilinear", antialias=True)
            for key in ROI_KEYS
        ]  # fmt: skip
        return torch.stack(crops, dim=1), batch[ROI_CONFIDENCE_KEY]

    def physical_state(self, batch: dict[str, Tensor]) -> Tensor:
        """(B, S) the measured ``observation.state`` of a preprocessed batch in physical units (rad, m): the
        preprocessor's normalization undone (`calibration.state_denormalization`)."""
        return batch[OBS_STATE] * self.state_scale + self.state_shift

    def _validate_observation(self, batch: dict[str, Tensor]) -> None:
        for key, feature in self.config.image_features.items():
            if key not in batch:
                raise ValueError(
                    f"Missing camera '{key}' (expected (B, {', '.join(map(str, feature.shape))})); the batch has "
                    f"{sorted(k for k in batch if k.startswith('observation'))}."
                )
            image = batch[key]
            if image.ndim != 4 or image.shape[1] != 3:
                raise ValueError(f"Camera '{key}' must be (B, 3, H, W), got {tuple(image.shape)}.")
            check_finite(key, image)
        if self.state_dim:
            state = batch.get(OBS_STATE)
            if state is None or state.ndim != 2 or state.shape[1] != self.state_dim:
                got = None if state is None else tuple(state.shape)
                raise ValueError(f"'{OBS_STATE}' must be (B, {self.state_dim}), got {got}.")
            check_finite(OBS_STATE, state)
        if self.env_state_dim and self.state_estimator is None:
            env_state = batch.get(OBS_ENV_STATE)
            if env_state is None or env_state.ndim != 2 or env_state.shape[1] != self.env_state_dim:
                got = None if env_state is None else tuple(env_state.shape)
                raise ValueError(
                    f"'{OBS_ENV_STATE}' must be (B, {self.env_state_dim}), got {got}. This policy was trained with "
                    "the environment state: evaluate it in an env that provides it (saivla_bimanual: "
                    "--env.environment_state=true; `saivla eval` sets it from the checkpoint)."
                )
            check_finite(OBS_ENV_STATE, env_state)


def _tasks(batch: dict, batch_size: int) -> list[str]:
    tasks = batch.get(TASK)
    if isinstance(tasks, str):
        tasks = [tasks] * batch_size
    if not isinstance(tasks, Sequence) or len(tasks) != batch_size:
        raise ValueError(
            f"SaiVLA needs the instruction under '{TASK}' as {batch_size} strings (one per sample); got {tasks!r}."
        )
    return list(tasks)
