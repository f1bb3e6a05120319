"""A visual estimator of the environment state: the object's pose and the goal read from the main view.

Our addition, not in the paper. The ladder (docs/experiments.md) shows `saivla` controls the sim when it is told the
object's pose and the goal (`observation.environment_state`, R1), and that R1 keeps most of its success when the
pose it is told is 1 cm off (`experiments/pose_probe.py`'s estimator-error lies). This module estimates that state
from pixels, so a policy can run without the privileged input: a small CNN over the main view whose last feature
map is read by a spatial soft-argmax (one expected image position per channel, sub-pixel: Levine et al. 2016, the
keypoints LeRobot's diffusion policy uses), then an MLP to the normalized environment state. It is trained on the
recorded environment state as a regression label (the label is never an input at inference).

A trained estimator is one safetensors file (`save_estimator`: weights, the output's normalization in physical units,
the view size); `saivla attach-estimator` (`lerobot_saivla.attach`) puts it inside a pose-given `saivla` checkpoint
(`SaiVLAConfig.environment_state_estimator`), which then runs from pixels alone. Several files trained apart (other
seeds) make an `EstimatorEnsemble`: their readings averaged in physical units.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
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


class EstimatorEnsemble(nn.Module):
    """Several `StateEstimator`s of one architecture, trained apart (other seeds), read as one: each member's output
    in physical units (its own ``member_mean`` / ``member_std``), averaged, normalized again with the members' mean
    normalization (``normalization()``). Main view (B, 3, H, W) in [0, 1] → (B, out_dim), like one estimator."""

    def __init__(self, image_size: tuple[int, int], out_dim: int, members: int, channels: int = 64,
                 keypoints: int = 64, hidden: int = 256) -> None:  # fmt: skip
        super().__init__()
        if members < 2:
            raise ValueError(f"An EstimatorEnsemble needs at least 2 members, got {members}: use a StateEstimator.")
        self.members = nn.ModuleList(StateEstimator(image_size, out_dim, channels, keypoints, hidden)
                                     for _ in range(members))  # fmt: skip
        self.image_size = self.members[0].image_size
        self.register_buffer("member_mean", torch.zeros(members, out_dim))  # (M, E) physical units
        self.register_buffer("member_std", torch.ones(members, out_dim))

    def normalization(self) -> tuple[Tensor, Tensor]:
        """(E,), (E,): the mean and std the ensemble's output is normalized with."""
        return self.member_mean.mean(dim=0), self.member_std.mean(dim=0)

    def forward(self, image: Tensor) -> Tensor:
        outputs = torch.stack([member(image) for member in self.members])  # (M, B, E) normalized per member
        physical = outputs * self.member_std[:, None] + self.member_mean[:, None]  # (M, B, E)
        mean, std = self.normalization()
        return (physical.mean(dim=0) - mean) / std  # (B, E)


SPEC_KEYS = ("image_key", "image_size", "out_dim", "channels", "keypoints", "hidden", "unit_quaternion")
OPTIONAL_SPEC_KEYS = ("members",)  # an ensemble's size (absent: one StateEstimator)


def estimator_spec(model: StateEstimator | EstimatorEnsemble, image_key: str,
                   unit_quaternion: tuple[int, int] | None) -> dict[str, Any]:  # fmt: skip
    """The architecture of ``model`` as `SaiVLAConfig.environment_state_estimator` stores it (JSON): the camera it
    reads, its view size and widths, the output slice renormalized to a unit quaternion (None: none) and, for an
    ensemble, its number of members."""
    members = len(model.members) if isinstance(model, EstimatorEnsemble) else 1
    one = model.members[0] if members > 1 else model
    first, last = one.convs[0], one.convs[-1]
    spec = {"image_key": image_key, "image_size": list(one.image_size), "out_dim": one.mlp[-1].out_features,
            "channels": first.out_channels * 2, "keypoints": last.out_channels, "hidden": one.mlp[0].out_features,
            "unit_quaternion": list(unit_quaternion) if unit_quaternion is not None else None}  # fmt: skip
    return {**spec, "members": members} if members > 1 else spec


def check_estimator_spec(spec: dict[str, Any]) -> None:
    """Refuse an `environment_state_estimator` entry that `estimator_from_spec` cannot build, saying what is wrong."""
    if not isinstance(spec, dict) or sorted(set(spec) - set(OPTIONAL_SPEC_KEYS)) != sorted(SPEC_KEYS):
        got = sorted(spec) if isinstance(spec, dict) else type(spec).__name__
        raise ValueError(f"environment_state_estimator must be a dict with keys {list(SPEC_KEYS)}, optionally "
                         f"{list(OPTIONAL_SPEC_KEYS)} (`saivla attach-estimator` writes it); got {got}.")  # fmt: skip
    if "members" in spec and (not isinstance(spec["members"], int) or spec["members"] < 2):
        raise ValueError(f"environment_state_estimator.members must be an integer ≥ 2 (an ensemble; leave it out "
                         f"for one estimator); got {spec['members']!r}.")  # fmt: skip
    size, quaternion = spec["image_size"], spec["unit_quaternion"]
    if len(size) != 2 or any(int(v) <= 0 or int(v) % 4 for v in size):
        raise ValueError(f"environment_state_estimator.image_size must be (H, W), multiples of 4; got {size}.")
    if quaternion is not None and (len(quaternion) != 2 or not 0 <= quaternion[0] < quaternion[1] <= spec["out_dim"]
                                   or quaternion[1] - quaternion[0] != 4):  # fmt: skip
        raise ValueError(f"environment_state_estimator.unit_quaternion must be a slice [start, start + 4) within the "
                         f"{spec['out_dim']} outputs, or null; got {quaternion}.")  # fmt: skip


def estimator_from_spec(spec: dict[str, Any]) -> StateEstimator | EstimatorEnsemble:
    check_estimator_spec(spec)
    size, out_dim = tuple(int(v) for v in spec["image_size"]), int(spec["out_dim"])
    widths = int(spec["channels"]), int(spec["keypoints"]), int(spec["hidden"])
    if "members" in spec:
        return EstimatorEnsemble(size, out_dim, spec["members"], *widths)
    return StateEstimator(size, out_dim, *widths)


def ensemble_of(estimators: list[tuple[StateEstimator, Tensor, Tensor]]) -> EstimatorEnsemble:
    """`load_estimator`'s (model, mean, std) for each of several files → one `EstimatorEnsemble` holding them."""
    first = estimators[0][0]
    widths = estimator_spec(first, "", None)
    for model, *_ in estimators[1:]:
        if estimator_spec(model, "", None) != widths:
            raise ValueError(f"An ensemble's estimators must share one architecture; got {widths} and "
                             f"{estimator_spec(model, '', None)}.")  # fmt: skip
    ensemble = EstimatorEnsemble(first.image_size, widths["out_dim"], len(estimators), widths["channels"],
                                 widths["keypoints"], widths["hidden"])  # fmt: skip
    for member, (model, *_) in zip(ensemble.members, estimators, strict=True):
        member.load_state_dict(model.state_dict())
    with torch.no_grad():
        ensemble.member_mean.copy_(torch.stack([mean for _, mean, _ in estimators]))
        ensemble.member_std.copy_(torch.stack([std for _, _, std in estimators]))
    return ensemble.eval()


def physical_estimate(model: StateEstimator, image: Tensor, mean: Tensor, std: Tensor,
                      unit_quaternion: tuple[int, int] | list[int] | None = None) -> Tensor:  # fmt: skip
    """(B, 3, H, W) views in [0, 1] → (B, E) the estimated state in physical units (the output's normalization
    ``mean`` / ``std`` undone), the ``unit_quaternion`` slice renormalized to a unit quaternion. No gradient."""
    with torch.no_grad():
        physical = model(image) * std + mean  # (B, E)
        if unit_quaternion is not None:
            start, stop = unit_quaternion
            quaternion = physical[:, start:stop]
            physical = torch.cat([physical[:, :start], quaternion / quaternion.norm(dim=-1, keepdim=True).clamp_min(
                1e-6), physical[:, stop:]], dim=-1)  # fmt: skip
    return physical


def to_batch(views: np.ndarray) -> torch.Tensor:
    """(B, H, W, 3) uint8 views → (B, 3, H, W) float in [0, 1], the estimator's input (as LeRobot's env
    preprocessing converts a camera)."""
    return torch.from_numpy(np.ascontiguousarray(views)).permute(0, 3, 1, 2).float().div_(255.0)


def save_estimator(path: Path, model: StateEstimator, mean: Tensor, std: Tensor) -> None:
    """One file: the network's tensors, the output's normalization (physical units) and the view size."""
    from safetensors.torch import save_file

    size = torch.tensor(model.image_size)
    save_file({**model.state_dict(), "target_mean": mean, "target_std": std, "image_size": size}, str(path))


def load_estimator(path: Path) -> tuple[StateEstimator, Tensor, Tensor]:
    """`save_estimator`'s file → (the estimator in eval mode, target mean, target std)."""
    from safetensors.torch import load_file

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"No estimator file at {path}: expected the estimator.safetensors that "
                                "`python -m experiments.pose_estimator --save-dir DIR` writes.")  # fmt: skip
    weights = load_file(str(path))
    missing = [key for key in ("target_mean", "target_std", "image_size") if key not in weights]
    if missing:
        raise ValueError(f"{path} is not a saved StateEstimator (no {missing}); expected `save_estimator`'s file.")
    mean, std = weights.pop("target_mean"), weights.pop("target_std")
    model = StateEstimator(tuple(int(v) for v in weights.pop("image_size")), len(mean))
    model.load_state_dict(weights)
    return model.eval(), mean, std


def end_effector_hands(state: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """(B, 14) end-effector states in physical units (`EE_STATE_NAMES`) → what `ObjectInHandTracker.update` reads of
    the robot: (B, A, 3) grasp centres and (B, A) hand openings (m), (B, A, 3) closing axes (`ARMS` order)."""
    from lerobot_saivla.robot.kinematics import closing_axes
    from lerobot_saivla.robot.model import ARMS, EE_HAND_INDEX, EE_POSITION_SLICES

    centres = torch.stack([state[:, EE_POSITION_SLICES[arm]] for arm in ARMS], dim=1)
    openings = torch.stack([state[:, EE_HAND_INDEX[arm]] for arm in ARMS], dim=1)
    axes = torch.as_tensor(closing_axes(state.detach().double().cpu().numpy()), dtype=centres.dtype,
                           device=centres.device)  # fmt: skip
    return centres, openings, axes


class ObjectInHandTracker:
    """The estimated object position, carried with the hand that holds it (our addition).

    A view reads the object to 0.2–0.9 cm while it rests on the table but 1.5–3 cm once a hand carries it (the hand
    hides it; docs/experiments.md "Which part of the estimate breaks move_by_distance"), while the robot state gives
    each grasp centre exactly, every control step. So the tracker keeps the object's latest resting estimate (on the
    table, no grasp centre within ``clear_m``: a hand above the object hides it too) and, per hand, the grasp centre
    at the step it closed (``close_m`` narrower than at the episode's first step). Once a hand that closed within
    ``near_m`` of the resting object has risen ``lift_m`` above where it closed, it holds the object: the object is
    that hand's grasp centre plus the offset it closed at (resting estimate − grasp centre at closing, less its
    component along the hand's closing axis where given: the fingers centre it), until the hand opens again
    (``close_m`` wider than when it closed) or a reading puts the object ``lose_m`` from where the hand carries it
    (dropped); let go, the object rests where the hand set it down. Without a hold the reading passes through.

    Call ``update`` every control step of one batch of episodes with the robot state, and with the view's reading
    where there is one (a chunk's first step); ``reset`` between episodes.
    """

    def __init__(self, close_m: float = 0.005, lift_m: float = 0.02, near_m: float = 0.04, clear_m: float = 0.05,
                 lose_m: float = 0.08) -> None:  # fmt: skip
        self.close_m, self.lift_m, self.near_m, self.clear_m, self.lose_m = close_m, lift_m, near_m, clear_m, lose_m
        self.reset()

    def reset(self) -> None:
        self.first_opening: Tensor | None = None  # (B, A) the hands' openings at the episode's first step, m
        self.closed_at: Tensor | None = None  # (B, A, 3) each hand's grasp centre when it closed (NaN: open)
        self.closed_opening: Tensor | None = None  # (B, A) its opening then
        self.closed_axis: Tensor | None = None  # (B, A, 3) its closing axis then
        self.resting: Tensor | None = None  # (B, 3) the object's latest estimate on the table, no hand holding it
        self.latest: Tensor | None = None  # (B, 3) the latest reading
        self.rest_z: Tensor | None = None  # (B,) the object's first estimated height
        self.holder: Tensor | None = None  # (B,) the holding hand, −1: none
        self.offset: Tensor | None = None  # (B, 3) object − the holding hand's grasp centre

    def update(self, grasp_centres: Tensor, openings: Tensor, estimate: Tensor | None = None,
               closing_axes: Tensor | None = None) -> Tensor | None:  # fmt: skip
        """grasp_centres (B, A, 3) and openings (B, A) of this control step, estimate (B, 3) the view's object
        position if read on it, m → (B, 3) the object position (the holding hand's grasp centre plus its offset,
        else the latest reading), or None before the first reading. ``closing_axes`` (B, A, 3), unit: the fingers
        centre the object along them, so the offset loses its component along the axis the hand closed on."""
        batch = grasp_centres.shape[0]
        if grasp_centres.ndim != 3 or grasp_centres.shape[-1] != 3 or openings.shape != grasp_centres.shape[:2] or (
                estimate is not None and tuple(estimate.shape) != (batch, 3)) or (
                closing_axes is not None and closing_axes.shape != grasp_centres.shape):  # fmt: skip
            got = None if estimate is None else tuple(estimate.shape)
            axes = None if closing_axes is None else tuple(closing_axes.shape)
            raise ValueError(f"ObjectInHandTracker.update expects grasp_centres (B, A, 3), openings (B, A), an "
                             f"estimate (B, 3) or None and closing_axes (B, A, 3) or None; got "
                             f"{tuple(grasp_centres.shape)}, {tuple(openings.shape)}, {got}, {axes}.")  # fmt: skip
        if self.first_opening is not None and self.first_opening.shape != openings.shape:
            raise ValueError(f"The tracker follows {tuple(self.first_opening.shape)} (episodes, hands); this "
                             f"step has {tuple(openings.shape)}. Call reset() when a new batch of episodes "
                             "starts.")  # fmt: skip
        if self.first_opening is None:
            self.first_opening = openings.clone()
            self.closed_at = torch.full_like(grasp_centres, float("nan"))
            self.closed_opening = openings.clone()
            self.closed_axis = torch.zeros_like(grasp_centres)  # (B, A, 3) the closing axis then (0: unknown)
            self.holder = torch.full((batch,), -1, dtype=torch.long, device=openings.device)
            self.offset = torch.zeros(batch, 3, dtype=grasp_centres.dtype, device=grasp_centres.device)
        rows = torch.arange(batch, device=openings.device)
        # each hand's closing: the grasp centre at the first step it is close_m narrower; open again clears it
        closed = openings < self.first_opening - self.close_m  # (B, A)
        closing = closed & self.closed_at[..., 0].isnan()
        self.closed_at = torch.where(closing[..., None], grasp_centres, self.closed_at)
        self.closed_opening = torch.where(closing, openings, self.closed_opening)
        if closing_axes is not None:
            self.closed_axis = torch.where(closing[..., None], closing_axes, self.closed_axis)
        reopened = openings > self.closed_opening + self.close_m
        self.closed_at = torch.where((~closed | reopened)[..., None], float("nan"), self.closed_at)
        held = self.holder >= 0
        hand = self.holder.clamp_min(0)
        carried = grasp_centres[rows, hand] + self.offset  # (B, 3)
        let_go = held & self.closed_at[rows, hand, 0].isnan()
        if estimate is not None:
            lost = held & ((carried - estimate).norm(dim=-1) > self.lose_m)
            let_go |= lost
            dropped = lost[:, None] & (torch.arange(openings.shape[1], device=openings.device) == hand[:, None])
            self.closed_at = torch.where(dropped[..., None], float("nan"), self.closed_at)  # re-grasp to take again
            if self.resting is None:
                self.resting, self.rest_z = estimate.clone(), estimate[:, 2].clone()
        if self.resting is not None:  # a set-down leaves the object where the hand let it go (a drop: as read)
            set_down = carried if estimate is None else torch.where(lost[:, None], estimate, carried)
            self.resting = torch.where(let_go[:, None], set_down, self.resting)
            if self.latest is not None:  # and is passed on as such until the next reading
                self.latest = torch.where(let_go[:, None], set_down, self.latest)
        self.holder = torch.where(let_go, -1, self.holder)
        if self.resting is None:
            return None
        # take hold: a hand that closed near the resting object and has risen lift_m since
        offset = self.resting[:, None] - self.closed_at  # (B, A, 3), NaN for open hands
        offset = offset - (offset * self.closed_axis).sum(dim=-1, keepdim=True) * self.closed_axis  # centred on it
        risen = grasp_centres[..., 2] > self.closed_at[..., 2] + self.lift_m
        takes = (self.holder < 0)[:, None] & risen & (offset.norm(dim=-1) < self.near_m)  # NaN compares False
        if takes.any():
            new = torch.where(takes, offset.norm(dim=-1), float("inf")).argmin(dim=-1)  # the nearest such hand
            taken = takes.any(dim=-1)
            self.holder = torch.where(taken, new, self.holder)
            self.offset = torch.where(taken[:, None], offset[rows, new], self.offset)
        if estimate is not None:
            self.latest = estimate.clone()
            clear = (estimate[:, None] - grasp_centres).norm(dim=-1).min(dim=-1).values > self.clear_m  # unhidden
            on_table = (self.holder < 0) & (estimate[:, 2] < self.rest_z + self.lift_m / 2) & clear
            self.resting = torch.where(on_table[:, None], estimate, self.resting)
        hand = self.holder.clamp_min(0)
        carried = grasp_centres[rows, hand] + self.offset
        return torch.where((self.holder >= 0)[:, None], carried, self.latest)
