"""Recording with LeRobot's own tools: the real `lerobot-record` with our sim robot and expert teleoperator, the
fast generator (same format), training LeRobot's ACT on a generated dataset, and Rerun files."""

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from lerobot_saivla.envs.configs import EVAL_SEED_LIMIT
from lerobot_saivla.recording.generate import GeneratorConfig, generate_dataset, parse_task_list
from lerobot_saivla.recording.saivla_sim import MOTOR_NAMES
from lerobot_saivla.robot.kinematics import ROBOT_MODEL_ID
from lerobot_saivla.utils.dataset import load_saivla_meta

BIN = Path(sys.executable).parent
TASK = "put the red cube into the pot"
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "MUJOCO_GL": "egl"}


def _record_command(root: Path, episodes: int, episode_s: float) -> list[str]:
    return [
        str(BIN / "lerobot-record"),
        "--robot.type=saivla_sim",
        "--robot.image_height=32",
        "--robot.image_width=40",
        f"--robot.dataset_root={root}",
        "--teleop.type=saivla_expert",
        "--dataset.repo_id=local/saivla_record",
        f"--dataset.root={root}",
        f"--dataset.single_task={TASK}",
        f"--dataset.num_episodes={episodes}",
        f"--dataset.episode_time_s={episode_s}",
        "--dataset.reset_time_s=0",
        "--dataset.fps=20",
        "--dataset.video=false",
        "--dataset.push_to_hub=false",
        "--play_sounds=false",
    ]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    root = tmp_path_factory.mktemp("record") / "dataset"
    result = subprocess.run(_record_command(root, 2, 1.5), capture_output=True, text=True, timeout=600, env=ENV)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-4000:]
    return root


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    root = tmp_path_factory.mktemp("generate") / "dataset"
    config = GeneratorConfig(
        root=root,
        repo_id="local/saivla_generated",
        tasks=parse_task_list(["put_in_pot:0", "move_by_distance:4"])[0],
        episodes_per_task=2,
        image_size=(32, 40),
        video=False,
        val_fraction=0.5,
        workers=2,
        rerun_path=root.parent / "episode0.rrd",
    )
    meta = generate_dataset(config, command="test")
    return root, meta


@pytest.mark.integration
def test_lerobot_record_with_the_expert_teleoperator_writes_a_loadable_dataset(recorded):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = LeRobotDataset("local/saivla_record", root=recorded)
    assert dataset.meta.total_episodes == 2
    assert dataset.fps == 20 and dataset.meta.robot_type == "saivla_sim"
    assert dataset.features["observation.state"]["names"] == MOTOR_NAMES  # 16-wide, calibration not folded in
    assert dataset.features["action"]["shape"] == (16,)
    assert dataset.features["observation.images.main"]["shape"] == (32, 40, 3)
    assert list(dataset.meta.tasks.index) == [TASK]
    frame = dataset[0]
    assert frame["task"] == TASK and frame["observation.images.main"].shape == (3, 32, 40)
    assert np.allclose(frame["observation.state"].numpy()[:7], [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785], atol=1e-3)
    # The expert drives the arm: the actions move away from home over the episode.
    actions = np.stack([dataset[i]["action"].numpy() for i in range(dataset.meta.episodes["length"][0])])
    assert np.abs(actions[-1] - actions[0]).max() > 0.01

    meta = load_saivla_meta(recorded)
    assert meta["robot_model_id"] == ROBOT_MODEL_ID and meta["state_names"] == MOTOR_NAMES
    calibration = meta["camera_calibration"]["main"]
    assert (calibration["width"], calibration["height"]) == (40, 32)
    assert np.allclose(np.asarray(calibration["K"])[:2, 2], [20.0, 16.0])  # principal point at the image centre
    assert np.allclose(np.asarray(calibration["R"]) @ np.asarray(calibration["R"]).T, np.eye(3), atol=1e-9)
    assert meta["tasks"][TASK]["prompt_fields"]["goal"] == TASK
    assert meta["recorder"]["scene_seeds"][0] == EVAL_SEED_LIMIT
    assert meta["teleoperation"]["source"] == "scripted_expert" and meta["teleoperation"]["rate_hz"] == 20


@pytest.mark.integration
def test_interrupted_recording_leaves_a_loadable_dataset(tmp_path):
    """Ctrl-C (SIGINT) in the middle of a recording, after LeRobot flushed its first block of episode metadata (it
    buffers 10 episodes): the episodes saved so far stay loadable, the interrupted one is dropped."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path / "dataset"
    process = subprocess.Popen(
        _record_command(root, 50, 1.0),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=ENV,
        # A shell without job control starts background jobs with SIGINT ignored, and an ignored signal stays ignored
        # across exec: Python then installs no KeyboardInterrupt handler. Give the recorder Ctrl-C's default.
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(process.stdout), daemon=True)  # never lets the pipe fill
    reader.start()
    deadline = time.time() + 300
    # The trigger is the recorder's own log line (not a wall-clock guess): episodes 0-11 are saved when it starts 12.
    while time.time() < deadline and process.poll() is None and not any("Recording episode 12" in x for x in lines):
        time.sleep(0.1)
    assert process.poll() is None, "".join(lines)[-3000:]  # still recording: the signal interrupts it
    process.send_signal(signal.SIGINT)
    process.wait(timeout=300)
    reader.join(timeout=30)
    output = "".join(lines)
    assert "KeyboardInterrupt" in output, output[-3000:]  # it stopped on the signal, not by finishing
    dataset = LeRobotDataset("local/saivla_record", root=root)
    assert 12 <= dataset.meta.total_episodes <= 13, output[-3000:]
    assert len(dataset) == sum(dataset.meta.episodes["length"])  # no half-written episode
    assert dataset[len(dataset) - 1]["observation.state"].shape == (16,)
    assert load_saivla_meta(root)["robot_model_id"] == ROBOT_MODEL_ID  # the meta was still written


@pytest.mark.integration
def test_generator_writes_the_lerobot_record_format_with_seeds_and_stratified_splits(generated, recorded):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root, meta = generated
    dataset = LeRobotDataset("local/saivla_generated", root=root)
    record_info = json.loads((recorded / "meta" / "info.json").read_text())
    generated_info = json.loads((root / "meta" / "info.json").read_text())
    assert generated_info["features"] == record_info["features"]  # the same format as lerobot-record
    assert generated_info["robot_type"] == record_info["robot_type"] == "saivla_sim"
    assert dataset.meta.total_episodes == 4
    seeds = [e["seed"] for e in meta["episodes"]]
    assert len(set(seeds)) == 4 and min(seeds) >= EVAL_SEED_LIMIT
    assert all(e["success"] for e in meta["episodes"])  # only successful demonstrations are kept
    # One demonstration per episode, ending in success: episode lengths match the expert runs.
    assert list(dataset.meta.episodes["length"]) == [e["length"] for e in meta["episodes"]]
    by_split = {name: sorted((meta["episodes"][i]["suite"], meta["episodes"][i]["task_id"]) for i in ids)
                for name, ids in meta["splits"].items()}  # fmt: skip
    assert by_split["train"] == by_split["val"] == [("move_by_distance", 4), ("put_in_pot", 0)]  # stratified
    assert set(meta["tasks"]) == {"put the red cube into the pot", "move the blue cube left by 5 cm"}
    assert meta["tasks"]["move the blue cube left by 5 cm"]["prompt_fields"]["constraints"]
    assert set(dataset.meta.tasks.index) == set(meta["tasks"])


@pytest.mark.integration
def test_generator_resumes_without_repeating_seeds(tmp_path):
    root = tmp_path / "dataset"
    base = dict(root=root, tasks={"move_by_distance": [0]}, image_size=(16, 16), video=False, workers=1)
    generate_dataset(GeneratorConfig(episodes_per_task=1, **base))
    with pytest.raises(FileExistsError, match="--resume"):
        GeneratorConfig(episodes_per_task=2, **base)
    meta = generate_dataset(GeneratorConfig(episodes_per_task=2, resume=True, **base))
    seeds = [e["seed"] for e in meta["episodes"]]
    assert len(seeds) == 2 and len(set(seeds)) == 2
    assert meta["generator"]["skipped_duplicate_seeds"] == 1
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    assert LeRobotDataset("local/saivla_bimanual", root=root).meta.total_episodes == 2


def test_generator_rejects_bad_configurations(tmp_path):
    with pytest.raises(ValueError, match="seed_start must be ≥ 1000000"):
        GeneratorConfig(root=tmp_path / "a", seed_start=5)
    with pytest.raises(ValueError, match="Unknown suite 'pick'"):
        parse_task_list(["pick:0"])
    with pytest.raises(ValueError, match=r"task ids 0\.\.9"):
        GeneratorConfig(root=tmp_path / "b", tasks={"put_in_pot": [12]})
    with pytest.raises(ValueError, match="comma-separated integers"):
        parse_task_list(["put_in_pot:a,b"])
    with pytest.raises(ValueError, match="must be an integer"):
        parse_task_list(["put_in_pot:0@many"])
    with pytest.raises(ValueError, match="Episode counts must be ≥ 1"):
        GeneratorConfig(root=tmp_path / "c", episodes_per_suite={"put_in_pot": 0})


def test_task_lists_and_standard_sets_parse():
    from lerobot_saivla.recording.generate import STANDARD_SETS

    assert parse_task_list(["put_in_pot:0,2@7", "move_by_distance"]) == (
        {"put_in_pot": [0, 2], "move_by_distance": list(range(10))},
        {"put_in_pot": 7},
    )
    tasks, counts = parse_task_list(STANDARD_SETS["standard"])
    assert tasks == {"put_in_pot": [0, 1, 2], "move_by_distance": [0, 1, 2]} and set(counts.values()) == {50}


@pytest.mark.integration
def test_generated_dataset_trains_lerobot_act_and_opens_in_lerobot_dataset_viz(generated, tmp_path):
    root, _ = generated
    train = subprocess.run(
        [
            str(BIN / "lerobot-train"),
            "--policy.type=act",
            "--policy.push_to_hub=false",
            "--policy.pretrained_backbone_weights=null",
            "--policy.dim_model=64",
            "--policy.n_encoder_layers=1",
            "--policy.n_decoder_layers=1",
            "--policy.chunk_size=10",
            "--policy.n_action_steps=10",
            "--policy.device=cpu",
            "--dataset.repo_id=local/saivla_generated",
            f"--dataset.root={root}",
            f"--output_dir={tmp_path / 'act'}",
            "--wandb.enable=false",
            "--steps=3",
            "--batch_size=2",
            "--num_workers=0",
            "--save_checkpoint=false",
            "--log_freq=1",
        ],
        capture_output=True,
        text=True,
        timeout=900,
        env=ENV,
    )
    assert train.returncode == 0, train.stdout[-2000:] + train.stderr[-4000:]
    losses = re.findall(r"step:(\d+) .* loss:([0-9.]+)", train.stdout + train.stderr)
    assert [int(step) for step, _ in losses] == [1, 2, 3] and all(np.isfinite(float(v)) for _, v in losses)

    viz = subprocess.run(
        [
            str(BIN / "lerobot-dataset-viz"),
            "--repo-id=local/saivla_generated",
            f"--root={root}",
            "--episode-index=0",
            "--save=1",
            f"--output-dir={tmp_path / 'viz'}",
        ],
        capture_output=True,
        text=True,
        timeout=600,
        env=ENV,
    )
    assert viz.returncode == 0, viz.stdout[-2000:] + viz.stderr[-4000:]
    recordings = list((tmp_path / "viz").glob("*.rrd"))
    assert len(recordings) == 1 and recordings[0].stat().st_size > 10_000


@pytest.mark.integration
def test_generator_rerun_recording_draws_the_end_effectors_on_the_main_view(generated):
    from rerun.experimental import RrdReader

    root, _ = generated
    path = root.parent / "episode0.rrd"
    assert path.stat().st_size > 10_000
    entities = set(RrdReader(str(path)).store().schema().entity_paths())
    assert {"/cameras/main", "/cameras/main/end_effector/left", "/cameras/main/end_effector/right"} <= entities
    assert "/cameras/main/rois" in entities  # the wrist-ROI boxes with their confidences
    assert "/state/left_joint_1" in entities and "/action/right_gripper" in entities


def test_push_schedule_moves_arm_joints_only_in_seeded_spread_out_pushes():
    from lerobot_saivla.recording.generate import push_schedule
    from lerobot_saivla.robot.model import STATE_NAMES

    joints = [i for i, name in enumerate(STATE_NAMES) if "gripper" not in name]
    grippers = [i for i, name in enumerate(STATE_NAMES) if "gripper" in name]
    assert not push_schedule(1_000_000, 300, None, joints).any()  # clean demonstrations
    offsets = push_schedule(1_000_000, 300, (6.0, 60, 10), joints)  # (300, 16)
    assert offsets.shape == (300, 16) and not offsets[:, grippers].any()
    pushing = np.flatnonzero(np.abs(offsets).sum(1) > 0)
    starts = pushing[np.diff(pushing, prepend=-10) > 1]
    assert len(starts) >= 2 and all(30 <= gap - 10 <= 90 for gap in np.diff(starts))  # ½–1½ push_every apart
    assert all(np.allclose(offsets[s : s + 10], offsets[s]) for s in starts)  # each spread evenly over 10 steps
    assert np.array_equal(offsets, push_schedule(1_000_000, 300, (6.0, 60, 10), joints))  # seeded by the episode
    assert not np.array_equal(offsets, push_schedule(1_000_001, 300, (6.0, 60, 10), joints))
    totals = []  # every push's total per arm joint, over 40 episodes
    for episode_seed in range(1_000_000, 1_000_040):
        schedule = push_schedule(episode_seed, 300, (6.0, 60, 10), joints)
        moving = np.flatnonzero(np.abs(schedule).sum(1) > 0)
        totals += [10 * schedule[start, joints] for start in moving[np.diff(moving, prepend=-10) > 1]]
    totals = np.concatenate(totals)
    assert np.degrees(totals.std()) == pytest.approx(6.0, rel=0.15)  # std push_deg per joint


def test_pushed_demonstrations_record_the_experts_clean_recovery(tmp_path):
    from lerobot_saivla.envs.expert import JOINT_STEP
    from lerobot_saivla.recording.generate import push_schedule, run_demonstration
    from lerobot_saivla.robot.model import STATE_NAMES

    joints = [i for i, name in enumerate(STATE_NAMES) if "gripper" not in name]
    seed = 1_000_000
    clean = run_demonstration(("move_by_distance", 0, seed, (16, 16), False, 16))
    pushed = run_demonstration(("move_by_distance", 0, seed, (16, 16), False, 16, (6.0, 60, 10)))
    assert clean["success"] and pushed["success"]  # the expert recovers from every push
    assert np.array_equal(clean["executed"], clean["actions"])
    offsets = push_schedule(seed, len(pushed["actions"]), (6.0, 60, 10), joints)
    np.testing.assert_allclose(pushed["executed"] - pushed["actions"], offsets, atol=1e-6)
    # The recorded action is the expert's own next target, planned from the (pushed) target the env accepted:
    # within its joint rate limit of the last executed one, not of the last recorded one.
    step_from_executed = np.abs(pushed["actions"][1:, joints] - pushed["executed"][:-1, joints]).max()
    step_from_recorded = np.abs(pushed["actions"][1:, joints] - pushed["actions"][:-1, joints]).max()
    assert step_from_executed <= JOINT_STEP + 1e-5 < step_from_recorded
    assert len(pushed["actions"]) > len(clean["actions"])  # recovering takes extra steps


def test_generator_records_and_checks_the_perturbation(tmp_path):
    root = tmp_path / "dataset"
    base = dict(root=root, tasks={"move_by_distance": [0]}, image_size=(16, 16), video=False, workers=1)
    meta = generate_dataset(GeneratorConfig(episodes_per_task=1, push_deg=6.0, **base))
    assert meta["generator"]["perturbation"] == {"kind": "dart_pushes", "push_deg": 6.0, "push_every": 60,
                                                 "push_steps": 10}  # fmt: skip
    with pytest.raises(ValueError, match="--push-deg"):
        generate_dataset(GeneratorConfig(episodes_per_task=2, resume=True, **base))  # clean episodes: refused
    with pytest.raises(ValueError, match="push_deg >= 0"):
        GeneratorConfig(root=tmp_path / "x", push_deg=-1.0)
    with pytest.raises(ValueError, match="push_every >= 1"):
        GeneratorConfig(root=tmp_path / "y", push_deg=2.0, push_every=0)


def _takeover_checkpoint(dataset_root: Path, directory: Path) -> Path:
    """An untrained tiny saivla checkpoint for the dataset at ``dataset_root`` (it drives, it need not succeed)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    from lerobot_saivla import SaiVLAConfig
    from tests.tiny_models import TINY_POLICY_OVERRIDES, save_checkpoint

    meta = LeRobotDatasetMetadata("local/saivla_takeover", root=dataset_root)
    return save_checkpoint(SaiVLAConfig(**TINY_POLICY_OVERRIDES), meta, directory, seed=3)


@pytest.fixture(scope="module")
def takeover_base(tmp_path_factory):
    """A one-episode plain dataset and an untrained tiny checkpoint built for it."""
    root = tmp_path_factory.mktemp("takeover") / "dataset"
    base = dict(root=root, repo_id="local/saivla_takeover", tasks={"move_by_distance": [0]}, image_size=(16, 16),
                video=False, workers=1)  # fmt: skip
    generate_dataset(GeneratorConfig(episodes_per_task=1, **base))
    return base, _takeover_checkpoint(root, root.parent / "checkpoint")


def test_takeover_records_the_experts_recovery_from_where_the_policy_left_the_robot(takeover_base):
    import torch

    from lerobot_saivla.envs.bimanual_env import SaiVLABimanualEnv
    from lerobot_saivla.envs.expert import JOINT_STEP
    from lerobot_saivla.eval.runner import PolicyDriver
    from lerobot_saivla.recording.generate import run_demonstration, takeover_step
    from lerobot_saivla.robot.model import HOME_STATE

    _, checkpoint = takeover_base
    seed = 1_000_007
    result = run_demonstration(("move_by_distance", 0, seed, (16, 16), False, 16, None, (str(checkpoint), 30, 30)))
    assert result["takeover"] == {"policy_path": str(checkpoint), "policy_steps": 30, "policy_ended": False}
    assert result["success"]  # the expert finishes the task from the policy's state
    # The recording starts where the policy left the robot: replay the policy's 30 steps on the same seed.
    env = SaiVLABimanualEnv("move_by_distance", 0, 16, 16)
    observation, _ = env.reset(seed=seed)
    driver = PolicyDriver(checkpoint, "move_by_distance", (16, 16))
    torch.manual_seed(seed)
    driver.reset()
    for _ in range(30):
        observation, *_ = env.step(driver.act(env, observation))
    np.testing.assert_array_equal(result["states"][0], observation["agent_pos"])
    assert np.abs(env.commanded_target - HOME_STATE).max() > 5 * JOINT_STEP  # the policy did move the arms
    # The expert continues from the target the env accepted from the policy, at its own joint rate.
    assert np.abs(result["actions"][0] - env.commanded_target)[:7].max() <= JOINT_STEP + 1e-5
    env.close()
    draws = [takeover_step(s, 20, 160) for s in range(1_000_000, 1_000_200)]
    assert min(draws) >= 20 and max(draws) <= 160 and len(set(draws)) > 50  # uniform in [lo, hi], per episode
    assert takeover_step(seed, 20, 160) == takeover_step(seed, 20, 160)


def test_takeover_episodes_aggregate_with_the_plain_ones(takeover_base):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    base, checkpoint = takeover_base
    meta = generate_dataset(GeneratorConfig(episodes_per_task=2, resume=True, takeover_policy=str(checkpoint),
                                            takeover_steps=(10, 40), **base))  # fmt: skip
    plain = [e for e in meta["episodes"] if "takeover" not in e]
    taken = [e for e in meta["episodes"] if "takeover" in e]
    assert len(plain) == 1 and len(taken) == 2  # counted apart: 2 takeover episodes besides the plain one
    assert all(e["success"] and 10 <= e["takeover"]["policy_steps"] <= 40 for e in taken)
    assert len({e["seed"] for e in meta["episodes"]}) == 3  # new scenes, no seed repeated
    assert meta["generator"]["takeover"]["policy_steps"] == [10, 40]
    dataset = LeRobotDataset(base["repo_id"], root=base["root"])
    assert dataset.num_episodes == 3 and dataset.num_frames == sum(e["length"] for e in meta["episodes"])
    first, second = meta["generator"]["calls"]  # each call's provenance, not only the last call's
    assert first["takeover"] is None and first["episodes_written"] == 1
    assert second["takeover"]["policy_path"] == str(checkpoint) and second["episodes_written"] == 2
    assert meta["generator"]["attempts"] == first["attempts"] + second["attempts"]
    again = generate_dataset(GeneratorConfig(episodes_per_task=1, resume=True, **base))  # plain: already 1
    assert len(again["episodes"]) == 3
    assert len(again["generator"]["calls"]) == 3 and again["generator"]["calls"][2]["episodes_written"] == 0
    with pytest.raises(ValueError, match="0 <= lo <= hi"):
        GeneratorConfig(root=base["root"].parent / "x", takeover_policy=str(checkpoint), takeover_steps=(50, 10))
    with pytest.raises(FileNotFoundError, match="pretrained_model"):
        GeneratorConfig(root=base["root"].parent / "y", takeover_policy="/nonexistent/checkpoint")


def test_generator_refuses_to_add_to_a_dataset_whose_episodes_it_does_not_know(tmp_path):
    from tests.tiny_dataset import make_sim_dataset

    root = tmp_path / "recorded"
    make_sim_dataset(root, suite="move_by_distance", task_id=1, num_episodes=1, episode_length=8)  # lerobot-record's
    config = GeneratorConfig(root=root, repo_id="local/saivla_sim_tiny", tasks={"move_by_distance": [1]},
                             episodes_per_task=1, image_size=(32, 32), video=False, resume=True)  # fmt: skip
    with pytest.raises(ValueError, match="not saivla generate"):
        generate_dataset(config)
