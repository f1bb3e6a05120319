"""Geometry-tied wrist ROIs: crops centred on the rendered hands, box size from depth, padding, confidence."""

import numpy as np
import pytest
import torch

from lerobot_saivla.envs.bimanual_env import SaiVLABimanualEnv
from lerobot_saivla.robot.camera import occlusion_free, roi_confidence, roi_geometry
from lerobot_saivla.robot.model import ARMS, HOME_STATE
from lerobot_saivla.roi import crop_rois
from tests.markers import marker_scene, render_marker_segmentation

ROI = (64, 64)


def _marker_masks(env) -> np.ndarray:
    """(2, H, W) masks of a small marker sphere at each grasp centre, rendered by MuJoCo (nothing occludes it)."""
    model, data = marker_scene(env, radius=0.012)
    segmentation = render_marker_segmentation(model, data, *env.image_size)
    return np.stack([segmentation[..., 0] == model.geom(f"{arm}/marker").id for arm in ARMS]).astype(np.float32)


def test_crops_keep_the_rendered_hands_centred_while_the_arms_move():
    env = SaiVLABimanualEnv("put_in_pot", 0, 240, 320)
    observation, _ = env.reset(seed=0)
    calibration = env.camera_calibration("main")
    sweep = np.radians(np.linspace(-25, 25, 5))
    offsets, sizes = [], []
    for angle in sweep:  # swing both arms across the image (joint 1) and reach (joint 4)
        target = HOME_STATE.copy()
        target[[0, 8]] += [angle, -angle]
        target[[3, 11]] += abs(angle) * 0.5
        for _ in range(40):
            observation, *_ = env.step(target)
        geometry = roi_geometry(observation["agent_pos"], calibration)
        masks = torch.from_numpy(_marker_masks(env))[:, None]  # (2, 1, H, W)
        for index in range(len(ARMS)):
            crop = crop_rois(masks[index : index + 1], geometry.boxes[:, index : index + 1], ROI)[0, 0, 0]
            rows, cols = torch.nonzero(crop > 0.5, as_tuple=True)
            assert len(rows) > 3, "the hand left its ROI"
            centre = np.array([cols.float().mean() + 0.5, rows.float().mean() + 0.5])
            offsets.append(np.abs(centre - np.array(ROI[::-1]) / 2).max())
            sizes.append(geometry.boxes[0, index, 2])
        assert geometry.in_frame.min() > 0.99 and geometry.depth_valid.all()
    assert max(offsets) < 2.0, offsets  # within 2 ROI pixels of the centre (a 64-px crop of a ~45-px box)
    assert max(sizes) > min(sizes)  # boxes follow the hands' depth
    env.close()


def _camera(principal=(32.0, 32.0), t=(0.0, 0.0, 0.0)) -> dict:
    """A pinhole looking along world +z from the origin (R = I), 64×64 pixels, focal 100 px."""
    K = np.array([[100.0, 0.0, principal[0]], [0.0, 100.0, principal[1]], [0.0, 0.0, 1.0]])
    return {"K": K, "R": np.eye(3), "t": np.asarray(t), "width": 64, "height": 64}


def test_box_size_is_the_projected_hand_radius_and_scales_with_depth():
    near = roi_geometry(HOME_STATE, _camera(t=(0.0, 0.0, 0.0)))
    far = roi_geometry(HOME_STATE, _camera(t=(0.0, 0.0, 0.5)))  # the camera 0.5 m further back
    np.testing.assert_allclose(near.boxes[0, :, 2], 100 * 0.09 / near.depth[0])
    np.testing.assert_allclose(far.depth, near.depth + 0.5)
    assert (far.boxes[0, :, 2] < near.boxes[0, :, 2]).all()


def test_boxes_partly_outside_are_padded_and_hands_behind_the_camera_get_zero_confidence():
    camera = _camera(t=(0.0, 0.0, 0.5))
    centred = roi_geometry(HOME_STATE, camera)
    u, v = centred.boxes[0, 0, :2]
    edge = _camera(principal=(32.0 - u, 64.0 - v), t=(0.0, 0.0, 0.5))  # left hand centred on the left image edge
    geometry = roi_geometry(HOME_STATE, edge)
    assert geometry.boxes[0, 0, 0] == pytest.approx(0.0, abs=1e-9)
    assert geometry.in_frame[0, 0] == pytest.approx(0.5, abs=1e-6)
    image = torch.ones(1, 3, 64, 64)
    crop = crop_rois(image, geometry.boxes[:, :1], (16, 16))[0, 0]  # (3, 16, 16)
    assert crop[:, :, :7].max() == 0 and crop[:, :, 9:].min() == pytest.approx(1.0)  # left half padded with zeros
    behind = roi_geometry(HOME_STATE, _camera(t=(0.0, 0.0, -2.0)))
    assert not behind.depth_valid.any() and (roi_confidence(behind) == 0).all()
    assert crop_rois(image, behind.boxes, (8, 8)).abs().max() == 0
    assert (roi_confidence(centred, calibrated=False) == 0).all()


def test_an_occluding_surface_in_the_depth_buffer_lowers_confidence():
    geometry = roi_geometry(HOME_STATE, _camera(t=(0.0, 0.0, 0.5)))
    clear = np.full((1, 64, 64), 10.0)
    assert np.allclose(occlusion_free(clear, geometry), 1.0)
    blocked = clear.copy()
    blocked[0] = geometry.depth[0, 0] - 0.2  # something 20 cm in front of the hands everywhere
    confidence = roi_confidence(geometry, unoccluded=occlusion_free(blocked, geometry))
    assert (confidence == 0).all() and (roi_confidence(geometry) > 0).all()


def test_low_roi_confidence_switches_the_policy_to_conservative_decoding_and_back(tmp_path):
    from lerobot.policies.factory import make_policy

    from lerobot_saivla import SaiVLAConfig
    from tests.tiny_dataset import make_tiny_dataset
    from tests.tiny_models import TINY_POLICY_OVERRIDES

    dataset = make_tiny_dataset(tmp_path / "dataset", num_episodes=1, episode_length=12)
    # The paper's hysteresis decoding, whose thresholds the conservative settings raise.
    policy = make_policy(SaiVLAConfig(**TINY_POLICY_OVERRIDES, decoding="hysteresis"), ds_meta=dataset.meta)
    executor = policy.executor
    assert executor.conservative is None
    in_view = roi_confidence(roi_geometry(np.stack([HOME_STATE] * 2), _camera(t=(0.0, 0.0, 0.5))))
    out_of_view = roi_confidence(roi_geometry(np.stack([HOME_STATE] * 2), _camera(principal=(500.0, 32.0))))
    assert (in_view > 0.5).all() and (out_of_view < 0.5).all()
    mixed = np.stack([in_view[0], out_of_view[1]])  # sample 0 sees both hands, sample 1 lost them
    assert policy.set_roi_confidence(mixed).tolist() == [False, True]
    assert executor.conservative.tolist() == [False, True]
    # The flagged sample decodes with the conservative settings: stronger hysteresis keeps its previous decision
    # where the normal one would switch, and its temperature flattens the chunk.
    probs = torch.tensor([[0.1, 0.3, 0.6]]).repeat(2, 4, 1)  # p(+1) - p(0) = 0.3: above 0.2, below 0.35
    decision = executor.decide(probs, torch.zeros(2, 4))
    assert decision[0].tolist() == [1.0] * 4 and decision[1].tolist() == [0.0] * 4
    logits = torch.tensor([0.0, 0.0, 2.0]).repeat(2, 1, 4, 1)  # (B, K, D, 3)
    tempered = executor.probabilities(logits)
    assert tempered[1, 0, 0, 2] < tempered[0, 0, 0, 2]  # τ 1.0 vs 0.7
    policy.set_roi_confidence(np.stack([in_view[0], in_view[1]]))  # confidence returns
    assert executor.conservative.tolist() == [False, False]
    assert executor.decide(probs, torch.zeros(2, 4)).tolist() == [[1.0] * 4] * 2


def test_roi_fusion_lets_main_tokens_attend_to_confident_rois_and_falls_back_without_them():
    from lerobot_saivla.roi import ROIFusion

    torch.manual_seed(0)
    fusion = ROIFusion(dim=16, n_heads=2).eval()
    main, rois = torch.randn(2, 5, 16), torch.randn(2, 2, 3, 16)
    fused, roi_tokens = fusion(main, rois, torch.tensor([[1.0, 0.8], [0.0, 0.0]]))
    assert fused.shape == main.shape and roi_tokens.shape == (2, 6, 16)
    assert not torch.allclose(fused[0], main[0])  # confident ROIs change the main-view tokens
    torch.testing.assert_close(fused[1], main[1])  # no usable ROI: the main view alone
    # A masked ROI has no influence: changing the right ROI of a sample whose right confidence is 0.
    only_left = torch.tensor([[1.0, 0.0], [1.0, 0.0]])
    changed = rois.clone()
    changed[:, 1] += 5.0
    torch.testing.assert_close(fusion(main, rois, only_left)[0], fusion(main, changed, only_left)[0])
    fused.sum().backward()
    assert fusion.attention.in_proj_weight.grad is not None and torch.isfinite(fusion.roi_embeddings.grad).all()


def test_roi_processor_step_crops_like_the_geometry_and_round_trips_through_save_and_load(tmp_path):
    from lerobot.processor import PolicyProcessorPipeline
    from lerobot.processor.converters import batch_to_transition, transition_to_batch

    from lerobot_saivla.roi import ROI_CONFIDENCE_KEY, ROI_KEYS, SaiVLAROIStep

    env = SaiVLABimanualEnv("put_in_pot", 0, 96, 128)
    observation, _ = env.reset(seed=0)
    calibration = env.camera_calibration("main")
    env.close()
    step = SaiVLAROIStep(calibration=calibration, roi_size=(32, 32))
    pipeline = PolicyProcessorPipeline(steps=[step], name="roi_test", to_transition=batch_to_transition,
                                       to_output=transition_to_batch)  # fmt: skip
    image = torch.from_numpy(observation["pixels"]["main"]).permute(2, 0, 1).float()[None] / 255  # (1, 3, 96, 128)
    state = torch.from_numpy(observation["agent_pos"])[None]
    out = pipeline({"observation.images.main": image, "observation.state": state})
    geometry = roi_geometry(observation["agent_pos"], calibration)
    expected = crop_rois(image, geometry.boxes, (32, 32))
    for index, key in enumerate(ROI_KEYS):
        torch.testing.assert_close(out[key], expected[:, index])
    assert out[ROI_CONFIDENCE_KEY].shape == (1, 2) and (out[ROI_CONFIDENCE_KEY] > 0.9).all()
    # The main view at twice the calibrated size: K is rescaled, so the boxes scale with the image.
    big = torch.nn.functional.interpolate(image, scale_factor=2, mode="bilinear")
    doubled = pipeline({"observation.images.main": big, "observation.state": state})
    assert (doubled[ROI_KEYS[0]] - out[ROI_KEYS[0]]).abs().mean() < 0.02  # same content, resampled
    pipeline.save_pretrained(tmp_path)
    loaded = PolicyProcessorPipeline.from_pretrained(
        tmp_path, config_filename="roi_test.json", to_transition=batch_to_transition, to_output=transition_to_batch
    )
    assert loaded.steps[0].get_config() == step.get_config()
    torch.testing.assert_close(loaded({"observation.images.main": image, "observation.state": state})[ROI_KEYS[1]],
                               out[ROI_KEYS[1]])  # fmt: skip
    with pytest.raises(ValueError, match=r"float images in \[0, 1\]; got torch.uint8"):
        pipeline({"observation.images.main": (image * 255).to(torch.uint8), "observation.state": state})
    unc = SaiVLAROIStep(calibration=None)({"observation": {"observation.state": state}})  # no calibration: ROIs off
    assert ROI_KEYS[0] not in unc["observation"]
    with pytest.raises(ValueError, match=r"missing \['R', 't'\]"):
        SaiVLAROIStep(calibration={"K": np.eye(3), "width": 4, "height": 4})


@pytest.fixture(scope="module")
def calibrated_dataset(tmp_path_factory):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from tests.tiny_dataset import make_sim_dataset

    root = tmp_path_factory.mktemp("roi") / "dataset"
    make_sim_dataset(root, num_episodes=1, episode_length=16, image_size=(32, 32))
    return LeRobotDataset("local/saivla_sim_tiny", root=root, delta_timestamps={"action": [i / 20 for i in range(4)]})


def test_a_calibrated_dataset_turns_wrist_rois_on_and_they_reach_the_cerebellum(calibrated_dataset):
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    from lerobot_saivla import SaiVLAConfig
    from lerobot_saivla.roi import ROI_CONFIDENCE_KEY, ROI_KEYS, SaiVLAROIStep
    from tests.tiny_models import TINY_POLICY_OVERRIDES

    torch.manual_seed(0)
    policy = make_policy(SaiVLAConfig(**TINY_POLICY_OVERRIDES), ds_meta=calibrated_dataset.meta)
    assert policy.use_roi and policy.config.roi_calibration["width"] == 32
    assert any(k.startswith("cerebellum.roi_fusion.") for k in policy.state_dict())
    preprocessor, _ = make_pre_post_processors(policy.config, dataset_stats=calibrated_dataset.meta.stats)
    assert any(isinstance(step, SaiVLAROIStep) for step in preprocessor.steps)
    frames = [calibrated_dataset[i] for i in (0, 9)]
    batch = {k: torch.stack([f[k] for f in frames]) for k in frames[0] if isinstance(frames[0][k], torch.Tensor)}
    batch["task"] = [f["task"] for f in frames]
    batch = preprocessor(batch)
    assert batch[ROI_KEYS[0]].shape == (2, 3, 32, 32) and batch[ROI_CONFIDENCE_KEY].shape == (2, 2)
    loss, _ = policy.forward(batch)
    loss.backward()
    assert policy.cerebellum.roi_fusion.attention.in_proj_weight.grad.abs().sum() > 0  # ROIs feed the loss
    policy.eval()
    policy.reset()
    policy.select_action(batch)
    assert policy.executor.conservative is not None  # the ROI confidence reached the executor
    without = {k: v for k, v in batch.items() if k not in ROI_KEYS}
    with pytest.raises(ValueError, match="lacks"):
        policy.predict_action_chunk(without)
    off = make_policy(SaiVLAConfig(**TINY_POLICY_OVERRIDES, use_roi=False), ds_meta=calibrated_dataset.meta)
    assert not off.use_roi and not any("roi_fusion" in k for k in off.state_dict())


@pytest.mark.integration
@pytest.mark.parametrize("use_roi", [True, False])
def test_policies_with_and_without_rois_train_through_lerobot_train(calibrated_dataset, tmp_path, use_roi):
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    from tests.tiny_models import TINY_POLICY_OVERRIDES

    flags = [
        f"--policy.{k}={json.dumps(list(v)) if isinstance(v, tuple) else v}" for k, v in TINY_POLICY_OVERRIDES.items()
    ]
    result = subprocess.run(
        [str(Path(sys.executable).parent / "lerobot-train"), "--policy.type=saivla", "--policy.push_to_hub=false",
         f"--policy.use_roi={str(use_roi).lower()}", "--dataset.repo_id=local/saivla_sim_tiny",
         f"--dataset.root={calibrated_dataset.root}", f"--output_dir={tmp_path / 'train'}", "--wandb.enable=false",
         "--steps=2", "--save_freq=2", "--batch_size=2", "--num_workers=0", *flags],
        capture_output=True, text=True, timeout=900,
        env={**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "MUJOCO_GL": "egl"},
    )  # fmt: skip
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-4000:]
    checkpoint = tmp_path / "train" / "checkpoints" / "last" / "pretrained_model"
    config = json.loads((checkpoint / "config.json").read_text())
    assert (config["roi_calibration"] is not None) == use_roi
    preprocessor = (checkpoint / "policy_preprocessor.json").read_text()
    assert ("saivla_roi" in preprocessor) == use_roi


def test_the_sim_reports_an_occluded_hand_and_the_policy_then_decodes_conservatively(calibrated_dataset):
    import mujoco
    from lerobot.policies.factory import make_policy

    from lerobot_saivla import SaiVLAConfig
    from lerobot_saivla.robot.kinematics import forward_kinematics
    from lerobot_saivla.roi import ROI_CONFIDENCE_KEY, ROI_VISIBILITY_KEY, SaiVLAROIStep
    from tests.tiny_models import TINY_POLICY_OVERRIDES

    env = SaiVLABimanualEnv("put_in_pot", 0, 96, 128, roi_visibility=True)
    observation, info = env.reset(seed=1_000_000)
    assert np.allclose(info["roi_visibility"], 1.0)  # the hands' own fingers and palm do not count as occluders
    calibration = env.camera_calibration("main")
    camera = -np.asarray(calibration["R"]).T @ np.asarray(calibration["t"])
    hand = forward_kinematics(observation["agent_pos"][None])["left"]["position"][0]
    qpos = env._object_qpos  # the red cube, put on the ray from the camera to the left hand
    env.data.qpos[qpos : qpos + 3] = camera + 0.6 * (hand - camera)
    mujoco.mj_forward(env.model, env.data)
    visibility = env.hand_visibility()
    assert visibility[0] < 0.5 and visibility[1] == 1.0

    policy = make_policy(SaiVLAConfig(**TINY_POLICY_OVERRIDES), ds_meta=calibrated_dataset.meta)
    step = SaiVLAROIStep(calibration=calibration, roi_size=(16, 16))
    image = torch.from_numpy(env.render()).permute(2, 0, 1).float()[None] / 255
    state = torch.from_numpy(observation["agent_pos"])[None]
    env.close()
    frame = {"observation.images.main": image, "observation.state": state}
    hidden = step.observation({**frame, ROI_VISIBILITY_KEY: torch.from_numpy(visibility)[None]})[ROI_CONFIDENCE_KEY]
    threshold = policy.config.roi_confidence_threshold
    assert hidden[0, 0] < threshold <= hidden[0, 1]
    assert policy.set_roi_confidence(hidden).tolist() == [True]  # conservative decoding for this sample
    visible = step.observation({**frame, ROI_VISIBILITY_KEY: torch.ones(1, 2)})[ROI_CONFIDENCE_KEY]
    assert (visible >= threshold).all() and policy.set_roi_confidence(visible).tolist() == [False]


def test_a_dataset_without_calibration_trains_and_acts_with_rois_off_and_says_so_once(tmp_path, caplog):
    """Deliver 3: ROIs are on by default, but an uncalibrated dataset turns them off automatically (one log line)."""
    import logging

    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    from lerobot_saivla import SaiVLAConfig
    from lerobot_saivla.roi import ROI_KEYS, SaiVLAROIStep
    from tests.tiny_dataset import make_tiny_dataset
    from tests.tiny_models import TINY_POLICY_OVERRIDES

    plain = make_tiny_dataset(tmp_path / "plain", num_episodes=1, episode_length=12)
    chunk = [i / plain.meta.fps for i in range(TINY_POLICY_OVERRIDES["chunk_size"])]
    dataset = LeRobotDataset(plain.repo_id, root=tmp_path / "plain", delta_timestamps={"action": chunk})
    config = SaiVLAConfig(**TINY_POLICY_OVERRIDES)
    assert config.use_roi
    with caplog.at_level(logging.INFO, logger="lerobot_saivla.modeling_saivla"):
        policy = make_policy(config, ds_meta=dataset.meta)
    assert sum("wrist ROIs are off" in record.getMessage() for record in caplog.records) == 1
    assert not policy.use_roi and policy.config.roi_calibration is None
    assert not any("roi_fusion" in key for key in policy.state_dict())
    preprocessor, _ = make_pre_post_processors(policy.config, dataset_stats=dataset.meta.stats)
    frames = [dataset[i] for i in (0, 5)]
    batch = {k: torch.stack([f[k] for f in frames]) for k in frames[0] if isinstance(frames[0][k], torch.Tensor)}
    batch["task"] = [f["task"] for f in frames]
    batch = preprocessor(batch)
    assert not any(isinstance(step, SaiVLAROIStep) and step.calibration for step in preprocessor.steps)
    assert not set(ROI_KEYS) & set(batch)
    loss, _ = policy.forward(batch)
    loss.backward()
    policy.eval()
    assert policy.select_action(batch).shape == (2, policy.action_dim)
