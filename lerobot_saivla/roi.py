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

from lerobot_saivla.envs.model import ARMS

HAND_RADIUS_M = 0.09  # m: the sphere around the grasp centre that a wrist ROI must contain (fingers + palm)
MIN_DEPTH_M = 0.05  # m: closer than this to the camera (or behind it) is not a valid projection


@dataclass
class ROIGeometry:
    """Boxes and the per-ROI geometric quantities the confidence is made of."""

    boxes: np.ndarray  # (B, 2, 4) u, v, half width, half height (px)
    depth: np.ndarray  # (B, 2) m along the optical axis
    in_frame: np.ndarray  # (B, 2) fraction of the box area inside the image, 0..1
    depth_valid: np.ndarray  # (B, 2) bool


def roi_geometry(
    states: np.ndarray, calibration: dict, hand_radius: float = HAND_RADIUS_M, min_half_size: float = 4.0
) -> ROIGeometry:
    """Project both grasp centres of ``states`` into the camera of ``calibration`` (K, R, t, width, height).

    The half size of each square box is the projected hand radius f · r / depth (so it shrinks as the hand
    moves away), at least ``min_half_size`` pixels."""
    from lerobot_saivla.envs.bimanual_env import project_points
    from lerobot_saivla.envs.kinematics import forward_kinematics

    states = np.atleast_2d(np.asarray(states, dtype=np.float64))
    poses = forward_kinematics(states)
    focal = float(np.asarray(calibration["K"])[0, 0])
    width, height = int(calibration["width"]), int(calibration["height"])
    batch = states.shape[0]
    boxes = np.zeros((batch, len(ARMS), 4))
    depth = np.zeros((batch, len(ARMS)))
    for index, arm in enumerate(ARMS):
        uv, z = project_points(poses[arm]["position"].reshape(batch, 3), calibration)
        depth[:, index] = z
        valid = z > MIN_DEPTH_M
        half = np.where(valid, focal * hand_radius / np.maximum(z, MIN_DEPTH_M), 0.0)
        half = np.maximum(half, min_half_size)
        boxes[:, index] = np.stack([np.where(valid, uv[:, 0], -1e6), np.where(valid, uv[:, 1], -1e6), half, half], 1)
    u0, u1 = boxes[..., 0] - boxes[..., 2], boxes[..., 0] + boxes[..., 2]
    v0, v1 = boxes[..., 1] - boxes[..., 3], boxes[..., 1] + boxes[..., 3]
    inside_u = np.clip(np.minimum(u1, width) - np.maximum(u0, 0.0), 0.0, None)
    inside_v = np.clip(np.minimum(v1, height) - np.maximum(v0, 0.0), 0.0, None)
    in_frame = inside_u * inside_v / np.maximum((u1 - u0) * (v1 - v0), 1e-9)
    depth_valid = depth > MIN_DEPTH_M
    return ROIGeometry(boxes=boxes, depth=depth, in_frame=np.where(depth_valid, in_frame, 0.0), depth_valid=depth_valid)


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


def occlusion_free(
    depth_buffer: np.ndarray, geometry: ROIGeometry, margin: float = 0.03, own: np.ndarray | None = None
) -> np.ndarray:
    """(B, 2) fraction of 3×3 probe pixels around each projected grasp centre where the rendered depth is not in
    front of the hand by more than ``margin`` m (1 = unoccluded). depth_buffer: (B, H, W) metres along the axis;
    own: optional (B, 2, H, W) bool, pixels that show that hand itself (a segmentation buffer), never occluding."""
    batch, height, width = depth_buffer.shape
    result = np.zeros(geometry.depth.shape)
    offsets = np.array([-1, 0, 1]) * 0.25
    for b in range(batch):
        for r in range(geometry.depth.shape[1]):
            if not geometry.depth_valid[b, r]:
                continue
            u, v, half, _ = geometry.boxes[b, r]
            hits, total = 0, 0
            for du in offsets:
                for dv in offsets:
                    col, row = int(u + du * half), int(v + dv * half)
                    if 0 <= col < width and 0 <= row < height:
                        total += 1
                        itself = own is not None and own[b, r, row, col]
                        hits += bool(itself or depth_buffer[b, row, col] >= geometry.depth[b, r] - margin)
            result[b, r] = hits / total if total else 0.0
    return result


def roi_confidence(geometry: ROIGeometry, calibrated: bool = True, unoccluded: np.ndarray | None = None) -> np.ndarray:
    """(B, 2) confidence in [0, 1]: in-frame fraction × depth validity × (unoccluded fraction when a depth buffer
    is available) × calibration presence."""
    confidence = geometry.in_frame * geometry.depth_valid
    if unoccluded is not None:
        confidence = confidence * unoccluded
    return confidence * float(calibrated)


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
            self.calibration = {k: (np.asarray(v).tolist() if k in ("K", "R", "t") else v)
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
    from lerobot_saivla.envs.kinematics import ROBOT_MODEL_ID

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
