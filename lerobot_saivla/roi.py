"""Geometry-tied wrist ROIs (paper contribution 1, §ROI / Multi-View Integration): project each end-effector into
the main view through K, R, t, crop a box centred on it whose size follows the hand's projected extent, resize it
to the ROI size, and score how trustworthy the crop is.

Shapes: states (B, 16) (per arm 7 joints + 1 hand, left first); images (B, 3, H, W) in [0, 1]; boxes (B, 2, 4)
as (u_centre, v_centre, half_width, half_height) in pixels of the full-resolution main view (u right, v down,
pixel centres at half-integers).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from lerobot.configs.types import FeatureType, PipelineFeatureType, PolicyFeature
from lerobot.processor import ObservationProcessorStep, ProcessorStepRegistry
from lerobot.utils.constants import OBS_STATE
from torch import Tensor

from lerobot_saivla.robot.camera import HAND_RADIUS_M, ROIGeometry, roi_confidence, roi_geometry
from lerobot_saivla.robot.kinematics import ROBOT_MODEL_ID


def crop_rois(images: Tensor, boxes: Tensor | np.ndarray, size: tuple[int, int]) -> Tensor:
    """Crop every box from the full-resolution images and resize it to ``size`` (bilinear); parts outside the
    image are zero-padded. images (B, C, H, W), boxes (B, R, 4) → crops (B, R, C, h, w)."""
    boxes = torch.as_tensor(boxes, dtype=images.dtype, device=images.device)
    batch, rois = boxes.shape[:2]
    height, width = images.shape[-2:]
    out_h, out_w = size
    # Output pixel centres in [-1, 1] of the box, then in normalised image coordinates (align_corners=False).
    ys = (torch.arange(out_h, device=images.device, dtype=images.dtype) + 0.5) / out_h * 2 - 1
    xs = (torch.arange(out_w, device=images.device, dtype=images.dtype) + 0.5) / out_w * 2 - 1
    grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")  # (h, w)
    u = boxes[..., 0, None, None] + grid_x * boxes[..., 2, None, None]  # (B, R, h, w) pixels
    v = boxes[..., 1, None, None] + grid_y * boxes[..., 3, None, None]
    grid = torch.stack([u / width * 2 - 1, v / height * 2 - 1], dim=-1)  # (B, R, h, w, 2)
    source = images[:, None].expand(-1, rois, -1, -1, -1).flatten(0, 1)  # (B·R, C, H, W)
    crops = F.grid_sample(source, grid.flatten(0, 1), mode="bilinear", padding_mode="zeros", align_corners=False)
    return crops.unflatten(0, (batch, rois))  # (B, R, C, h, w)


class ROIFusion(torch.nn.Module):
    """Main-view tokens attend to the wrist-ROI tokens (paper §ROI / Multi-View Integration).

    ROI tokens (from the Cerebellum's shared ViT) get their own modality embedding and a per-ROI (left / right)
    embedding; the main-view tokens are updated by a pre-norm cross-attention to them with a residual. An ROI whose
    confidence is 0 is masked out; a sample with no usable ROI keeps its main-view tokens unchanged (the fallback
    to the main view). The ROI tokens are also returned, to be placed among the visual tokens of the sequence.
    """

    def __init__(self, dim: int, n_heads: int, num_rois: int = 2, attention_dropout: float = 0.0) -> None:
        super().__init__()
        self.query_norm = torch.nn.LayerNorm(dim)
        self.key_norm = torch.nn.LayerNorm(dim)
        self.attention = torch.nn.MultiheadAttention(dim, n_heads, dropout=attention_dropout, batch_first=True)
        self.modality_embedding = torch.nn.Parameter(torch.randn(dim) * 0.02)
        self.roi_embeddings = torch.nn.Parameter(torch.zeros(num_rois, dim))

    def forward(self, main: Tensor, rois: Tensor, confidence: Tensor) -> tuple[Tensor, Tensor]:
        """main (B, T_m, d), rois (B, R, T_r, d), confidence (B, R) in [0, 1] → fused main (B, T_m, d) and ROI
        tokens (B, R·T_r, d)."""
        tokens = rois.shape[2]
        roi_tokens = (rois + self.roi_embeddings[None, :, None] + self.modality_embedding).flatten(1, 2)
        usable = confidence > 0  # (B, R)
        any_usable = usable.any(dim=1)  # (B,)
        # Fully masked rows would give NaN: let such samples attend to everything, then drop their update.
        padding = ~(usable | ~any_usable[:, None]).repeat_interleave(tokens, dim=1)  # (B, R·T_r) True = ignore
        attended, _ = self.attention(
            self.query_norm(main), self.key_norm(roi_tokens), self.key_norm(roi_tokens),
            key_padding_mask=padding, need_weights=False,
        )  # fmt: skip
        fused = main + attended * any_usable[:, None, None].to(main.dtype)
        return fused, roi_tokens


ROI_KEYS = ("observation.images.left_roi", "observation.images.right_roi")
ROI_CONFIDENCE_KEY = "observation.roi_confidence"
ROI_BOXES_KEY = "observation.roi_boxes"
"""(B, 2, 4) u, v, half width, half height of each ROI in main-view pixels (for display: Rerun)."""
ROI_VISIBILITY_KEY = "observation.roi_visibility"
"""Optional input (B, 2): the unoccluded fraction of each hand (the sim's ``info["roi_visibility"]``, from its depth
and segmentation buffers); without it the confidence has no occlusion term."""


@ProcessorStepRegistry.register(name="saivla_roi")
@dataclass
class SaiVLAROIStep(ObservationProcessorStep):
    """Crops the two wrist ROIs from the full-resolution main view (paper §ROI), as a processor step saved with the
    checkpoint so that training, Stage-A caching and inference crop identically.

    Runs on the raw (unnormalized) ``observation.state``. Adds ``observation.images.{left,right}_roi``
    (B, 3, h, w), ``observation.roi_confidence`` (B, 2) and ``observation.roi_boxes`` (B, 2, 4); without
    calibration it adds nothing (ROIs off). The confidence includes the occlusion term when the observation carries
    ``observation.roi_visibility`` (B, 2). The calibration's K is rescaled when the main view arrives at another
    size than it was calibrated for.
    """

    calibration: dict | None = None  # K, R, t (nested lists), width, height of the main camera
    image_key: str = "observation.images.main"
    roi_size: tuple[int, int] = (256, 256)
    hand_radius: float = HAND_RADIUS_M

    def __post_init__(self) -> None:
        if self.calibration is not None:
            missing = {"K", "R", "t", "width", "height"} - set(self.calibration)
            if missing:
                raise ValueError(f"ROI calibration needs K, R, t, width and height; missing {sorted(missing)}.")
            self.calibration = {k: (np.asarray(v).tolist() if k in ("K", "R", "t", "dist") else v)
                                for k, v in self.calibration.items() if v is not None}  # fmt: skip
        self.roi_size = tuple(self.roi_size)

    def observation(self, observation: dict) -> dict:
        if self.calibration is None or self.image_key not in observation or OBS_STATE not in observation:
            return observation
        images, state = observation[self.image_key], observation[OBS_STATE]
        if images.ndim == 3:
            images, state = images[None], state.reshape(1, -1)
        if not torch.is_floating_point(images):
            raise ValueError(
                f"The ROI step expects '{self.image_key}' as float images in [0, 1]; got {images.dtype}. Convert "
                "frames first (uint8 / 255), as lerobot-train does before the preprocessor."
            )
        height, width = images.shape[-2:]
        geometry = self.geometry(state.detach().cpu().numpy(), height, width)
        crops = crop_rois(images, torch.from_numpy(geometry.boxes), self.roi_size)  # (B, 2, 3, h, w)
        for index, key in enumerate(ROI_KEYS):
            observation[key] = crops[:, index]
        visibility = observation.get(ROI_VISIBILITY_KEY)
        if visibility is not None:
            visibility = torch.as_tensor(visibility).reshape(-1, len(ROI_KEYS)).detach().cpu().numpy()
        confidence = roi_confidence(geometry, unoccluded=visibility)
        observation[ROI_CONFIDENCE_KEY] = torch.as_tensor(confidence, dtype=torch.float32, device=images.device)
        observation[ROI_BOXES_KEY] = torch.as_tensor(geometry.boxes, dtype=torch.float32, device=images.device)
        return observation

    def geometry(self, states: np.ndarray, height: int, width: int) -> ROIGeometry:
        """`roi_geometry` of raw states (B, 16) for a main view of ``height`` × ``width`` (K rescaled to it)."""
        calibration = dict(self.calibration)
        scale = np.diag([width / calibration["width"], height / calibration["height"], 1.0])
        calibration.update(K=scale @ np.asarray(calibration["K"]), width=width, height=height)
        return roi_geometry(states, calibration, self.hand_radius)

    def roi_meta(self) -> dict:
        """What the Stage-A cache records about this step (its ``roi_meta``): the step's config and a hash of the
        calibration, so a cache, a training run and an inference run can be checked to crop identically."""
        digest = hashlib.sha256(json.dumps(self.calibration, sort_keys=True).encode()).hexdigest()
        return {"step": "saivla_roi", **self.get_config(), "calibration_sha256": digest}

    def get_config(self) -> dict:
        return {"calibration": self.calibration, "image_key": self.image_key, "roi_size": list(self.roi_size),
                "hand_radius": self.hand_radius}  # fmt: skip

    def transform_features(self, features):
        if self.calibration is None:
            return features
        observation = dict(features.get(PipelineFeatureType.OBSERVATION, {}))
        for key in ROI_KEYS:
            observation[key] = PolicyFeature(type=FeatureType.VISUAL, shape=(3, *self.roi_size))
        return {**features, PipelineFeatureType.OBSERVATION: observation}


def roi_calibration_from_meta(meta: dict | None, camera: str) -> dict | None:
    """The main camera's calibration from a dataset's ``meta/saivla.json`` when its state is our robot's (the
    forward kinematics must fit it) and the camera has extrinsics; else None (ROIs off)."""
    meta = meta or {}
    calibration = (meta.get("camera_calibration") or {}).get(camera)
    if meta.get("robot_model_id") != ROBOT_MODEL_ID or calibration is None or calibration.get("R") is None:
        return None
    return calibration


def make_roi_step(config, image_key: str) -> SaiVLAROIStep | None:
    """The `saivla_roi` step of a policy config (None when its ROIs are off or it has no calibration)."""
    if not config.use_roi or config.roi_calibration is None:
        return None
    return SaiVLAROIStep(calibration=config.roi_calibration, image_key=image_key, roi_size=config.roi_size)
