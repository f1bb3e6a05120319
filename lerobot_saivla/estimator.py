"""A visual estimator of the environment state: the object's pose and the goal read from the main view.

Our addition, not in the paper. The ladder (docs/experiments.md) shows `saivla` controls the sim when it is told the
object's pose and the goal (`observation.environment_state`, R1), and that R1 keeps most of its success when the
pose it is told is 1 cm off (`experiments/pose_probe.py`'s estimator-error lies). This module estimates that state
from pixels, so a policy can run without the privileged input: a small CNN over the main view whose last feature
map is read by a spatial soft-argmax (one expected image position per channel, sub-pixel: Levine et al. 2016, the
keypoints LeRobot's diffusion policy uses), then an MLP to the normalized environment state. It is trained on the
recorded environment state as a regression label (the label is never an input at inference).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class SpatialSoftArgmax(nn.Module):
    """(B, C, h, w) feature maps → (B, C, 2) expected (x, y) in [-1, 1] of each channel's softmax over positions."""

    def __init__(self, height: int, width: int) -> None:
        super().__init__()
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, height), torch.linspace(-1, 1, width), indexing="ij")
        self.register_buffer("grid", torch.stack([xs.flatten(), ys.flatten()], dim=-1), persistent=False)  # (hw, 2)
        self.log_temperature = nn.Parameter(torch.zeros(()))

    def forward(self, features: Tensor) -> Tensor:
        weights = (features.flatten(2) / self.log_temperature.exp()).softmax(dim=-1)  # (B, C, hw)
        return weights @ self.grid  # (B, C, 2)


class StateEstimator(nn.Module):
    """Main view (B, 3, H, W) in [0, 1] → (B, out_dim) normalized environment state.

    Four 3×3 convolutions (stride 2, 1, 2, 1: H/4 × W/4 maps) with the pixel coordinates as two extra input channels,
    a spatial soft-argmax of ``keypoints`` channels plus their global average, and a two-layer MLP.
    """

    def __init__(self, image_size: tuple[int, int], out_dim: int, channels: int = 64, keypoints: int = 64,
                 hidden: int = 256) -> None:  # fmt: skip
        super().__init__()
        height, width = image_size
        if height % 4 or width % 4:
            raise ValueError(f"StateEstimator needs a view whose sides are multiples of 4, got {image_size}.")
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, height), torch.linspace(-1, 1, width), indexing="ij")
        self.register_buffer("coordinates", torch.stack([xs, ys])[None], persistent=False)  # (1, 2, H, W)
        self.image_size = (height, width)
        self.convs = nn.Sequential(
            nn.Conv2d(5, channels // 2, 3, stride=2, padding=1), nn.GELU(),
            nn.Conv2d(channels // 2, channels, 3, stride=1, padding=1), nn.GELU(),
            nn.Conv2d(channels, channels, 3, stride=2, padding=1), nn.GELU(),
            nn.Conv2d(channels, keypoints, 3, stride=1, padding=1),
        )  # fmt: skip
        self.soft_argmax = SpatialSoftArgmax(height // 4, width // 4)
        self.mlp = nn.Sequential(nn.Linear(keypoints * 3, hidden), nn.GELU(), nn.Linear(hidden, out_dim))

    def forward(self, image: Tensor) -> Tensor:
        if image.ndim != 4 or image.shape[1] != 3 or tuple(image.shape[2:]) != self.image_size:
            raise ValueError(f"StateEstimator expects images (B, 3, {self.image_size[0]}, {self.image_size[1]}), "
                             f"got {tuple(image.shape)}.")  # fmt: skip
        x = torch.cat([image * 2 - 1, self.coordinates.expand(image.shape[0], -1, -1, -1)], dim=1)  # (B, 5, H, W)
        features = self.convs(x)  # (B, k, H/4, W/4)
        points = self.soft_argmax(features)  # (B, k, 2)
        pooled = F.gelu(features).mean(dim=(2, 3))  # (B, k): is the keypoint's feature present at all
        return self.mlp(torch.cat([points.flatten(1), pooled], dim=-1)).float()  # (B, out_dim)
