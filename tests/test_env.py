"""The bimanual MuJoCo env `saivla_bimanual` (model, tasks, safety, calibration, LeRobot integration)."""

import math
import warnings

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import lerobot_saivla.envs  # noqa: F401  (registers the gym ids)
from lerobot_saivla.envs import GYM_IDS
from lerobot_saivla.envs.bimanual_env import MAX_TARGET_STEP, SaiVLABimanualEnv
from lerobot_saivla.envs.expert import GRIPPER_STEP, JOINT_STEP, ScriptedExpert
from lerobot_saivla.envs.tasks import MOVE_TOLERANCE, OBJECTS, TASKS
from lerobot_saivla.robot.camera import project_points
from lerobot_saivla.robot.kinematics import forward_kinematics
from lerobot_saivla.robot.model import (
    ACTION_HIGH,
    ACTION_LOW,
    ARMS,
    GRIPPER_CLOSED,
    HOME_STATE,
    ClothSpec,
    build_bimanual_spec,
    compile_bimanual_model,
)
from tests.markers import marker_scene, render_marker_segmentation

SIZE = 48


@pytest.fixture
def env():
    env = SaiVLABimanualEnv("put_in_pot", 0, SIZE, SIZE)
    yield env
    env.close()


@pytest.mark.parametrize("suite", list(GYM_IDS))
def test_gymnasium_check_env_passes_for_every_suite(suite):
    env = gym.make(GYM_IDS[suite], task_id=0, observation_height=SIZE, observation_width=SIZE)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a checker warning fails the test...
        # ...except its advice to normalise Box actions: ours are physical joint targets, by design.
        warnings.filterwarnings("ignore", message=".*symmetric and normalized space.*")
        check_env(env.unwrapped, skip_render_check=False)
    env.close()


@pytest.mark.parametrize(("with_pot", "cloth"), [(True, None), (False, None), (False, ClothSpec())])
def test_mjcf_compiles_and_steps_one_second_under_random_control_without_warnings(with_pot, cloth):
    model = compile_bimanual_model(list(OBJECTS.values()), wrist_cameras=True, with_pot=with_pot, cloth=cloth)
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
    rng = np.random.default_rng(0)
    low, high = model.actuator_ctrlrange.T
    for step in range(int(1.0 / model.opt.timestep)):
        if step % 25 == 0:
            data.ctrl[:] = rng.uniform(low, high)
        mujoco.mj_step(model, data)
    assert all(w.number == 0 for w in data.warning), [(i, w.number) for i, w in enumerate(data.warning) if w.number]
    assert np.all(np.isfinite(data.qpos))


@pytest.mark.parametrize("count", [9, 11])
def test_cloth_triangulation_is_mirror_symmetric_with_two_triangles_at_every_corner(count):
    cloth = ClothSpec(count=count)
    model = compile_bimanual_model(cloth=cloth)
    flex = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_FLEX, "cloth")
    start, number = model.flex_elemdataadr[flex], model.flex_elemnum[flex]
    triangles = model.flex_elem[start : start + 3 * number].reshape(-1, 3)  # (T, 3) compiled vertex ids
    np.testing.assert_array_equal(triangles, cloth.triangles())
    assert number == 2 * (count - 1) ** 2 and model.flex_vertnum[flex] == count**2
    n = count - 1
    for corner in [(0, 0), (0, n), (n, 0), (n, n)]:
        assert int((triangles == cloth.vertex(*corner)).any(axis=1).sum()) == 2, corner
    # Mirroring the vertex grid about either centre line maps the set of triangles onto itself.
    index = np.arange(count**2).reshape(count, count)  # index[ix, iy] = vertex(ix, iy)
    as_sets = {frozenset(t) for t in triangles.tolist()}
    for mirrored in (index[::-1, :], index[:, ::-1]):
        mapping = dict(zip(index.ravel().tolist(), mirrored.ravel().tolist(), strict=True))
        assert {frozenset(mapping[v] for v in t) for t in as_sets} == as_sets
    # Vertex (ix, iy) rests where the tasks expect it, and the cloth weighs 30 g.
    bodies = [model.body(f"cloth_{i}").id for i in range(count**2)]
    np.testing.assert_allclose(model.body_pos[bodies[cloth.vertex(n, 0)], :2], [cloth.half_extent, -cloth.half_extent])
    assert model.body_mass[bodies].sum() == pytest.approx(0.03)
    with pytest.raises(ValueError, match="odd"):
        ClothSpec(count=10)


def test_model_structure():
    spec = build_bimanual_spec([OBJECTS["red cube"]])
    model = spec.compile()
    for arm in ARMS:
        assert [model.joint(f"{arm}/joint{i}").name for i in range(1, 8)]
        assert model.site(f"{arm}/tcp") and model.camera(f"{arm}/wrist")
    assert model.nu == 16 and model.key("home")
    # Franka joint limits on every arm joint.
    np.testing.assert_allclose(model.jnt_range[model.joint("left/joint4").id], [-3.0718, -0.0698])
    np.testing.assert_allclose(model.jnt_range[model.joint("right/joint6").id], [-0.0175, 3.7525])


def test_same_seed_gives_identical_observations(env):
    first, _ = env.reset(seed=7)
    trajectory_a = [env.step(HOME_STATE + 0.01)[0] for _ in range(3)]
    second, _ = env.reset(seed=7)
    trajectory_b = [env.step(HOME_STATE + 0.01)[0] for _ in range(3)]
    for a, b in zip([first, *trajectory_a], [second, *trajectory_b], strict=True):
        assert np.array_equal(a["pixels"]["main"], b["pixels"]["main"])
        assert np.array_equal(a["agent_pos"], b["agent_pos"])
    third, _ = env.reset(seed=8)
    assert not np.array_equal(first["pixels"]["main"], third["pixels"]["main"])


def test_observation_layout_and_task_text(env):
    observation, info = env.reset(seed=0)
    assert observation["pixels"]["main"].shape == (SIZE, SIZE, 3) and observation["pixels"]["main"].dtype == np.uint8
    assert observation["agent_pos"].shape == (16,) and observation["agent_pos"].dtype == np.float32
    np.testing.assert_allclose(observation["agent_pos"], HOME_STATE, atol=1e-3)
    assert env.task_description == info["task"] == "put the red cube into the pot"
    assert set(env.prompt_fields) == {"goal", "constraints", "objects", "failure_cases", "environment"}
    assert "camera_calibration" in info and set(info["camera_calibration"]["main"]) >= {"K", "R", "t"}


def test_default_main_view_is_the_papers_1028x800_with_its_calibration():
    env = SaiVLABimanualEnv("put_in_pot", 0)
    observation, info = env.reset(seed=0)
    assert observation["pixels"]["main"].shape == (800, 1028, 3)
    calibration = info["camera_calibration"]["main"]
    assert (calibration["width"], calibration["height"]) == (1028, 800)
    np.testing.assert_allclose(np.asarray(calibration["K"])[:2, 2], [1028 / 2, 800 / 2], atol=1.0)  # centred
    env.close()


def test_wrist_cameras_are_optional_observations():
    env = SaiVLABimanualEnv("move_by_distance", 2, SIZE, SIZE, wrist_cameras=True, wrist_size=(24, 32))
    observation, info = env.reset(seed=0)
    assert set(observation["pixels"]) == {"main", "left_wrist", "right_wrist"}
    assert observation["pixels"]["left_wrist"].shape == (24, 32, 3)
    assert set(info["camera_calibration"]) == {"main", "left/wrist", "right/wrist"}
    env.close()


def test_actions_are_clipped_to_limits_and_per_step_change(env):
    env.reset(seed=0)
    _, _, _, _, info = env.step(HOME_STATE + 1.0)  # far beyond the per-step limit
    assert info["action_clamped"]
    joints = [i for i in range(16) if i % 8 != 7]  # the hands start fully open: +1 m is clipped to the limit
    np.testing.assert_allclose(np.abs(env._target - HOME_STATE)[joints], MAX_TARGET_STEP[joints], rtol=1e-5)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.full(16, 100.0, dtype=np.float32))
    assert info["action_clamped"] and np.all(env._target <= ACTION_HIGH) and np.all(env._target >= ACTION_LOW)
    assert info["safety_clamped"] and info["hand_saturated"]


def test_a_hand_commanded_past_open_saturates_without_a_safety_intervention(env):
    from lerobot_saivla.robot.model import HAND_INDEX

    env.reset(seed=0)
    past_open = HOME_STATE.copy()  # the hands start fully open
    past_open[HAND_INDEX["left"]] += 0.0005  # 0.5 mm past open, as an integrating executor commands it
    _, _, _, _, info = env.step(past_open)
    assert info["action_clamped"] and info["hand_saturated"] and not info["safety_clamped"]
    assert not info["joint_limit_clamped"].any() and not info["speed_limit_clamped"].any()  # a hand: not a joint
    _, _, _, _, info = env.step(HOME_STATE)  # within range, within every bound
    assert not info["action_clamped"] and not info["hand_saturated"] and not info["safety_clamped"]
    beyond_limit = HOME_STATE.copy()
    beyond_limit[0] = ACTION_HIGH[0] + 0.1  # an arm joint past its limit (and far beyond one step): safety
    _, _, _, _, info = env.step(beyond_limit)
    assert info["safety_clamped"] and not info["hand_saturated"]
    only_first = np.arange(16) == 0  # the report says which joint: the first, at its limit and its speed bound
    np.testing.assert_array_equal(info["joint_limit_clamped"], only_first)
    np.testing.assert_array_equal(info["speed_limit_clamped"], only_first)


def test_workspace_guard_stops_an_arm_at_the_table_and_lets_everything_else_through(env):
    from lerobot_saivla.envs.bimanual_env import WORKSPACE_LOW

    env.reset(seed=0)
    target = HOME_STATE.copy()
    infos, floors = [], []
    for _ in range(60):  # push the left elbow down until the hand would go through the table
        target[1] += math.radians(5)
        target[3] += math.radians(3)
        target[8] += math.radians(0.5)  # the right arm turns a little; both hands close
        target[[7, 15]] = np.maximum(target[[7, 15]] - 0.001, GRIPPER_CLOSED)
        *_, info = env.step(target)
        infos.append(info)
        floors.append(forward_kinematics(env._target[None])["left"]["position"][0, 2])  # commanded grasp centre z
        if info["workspace_violation"]:  # only the left arm's joints are held back, and only as far as needed
            np.testing.assert_allclose(env._target[8:], target[8:], atol=1e-6)
            np.testing.assert_allclose(env._target[7], target[7], atol=1e-6)
    assert any(i["workspace_violation"] for i in infos)
    assert min(floors) >= WORKSPACE_LOW[2] - 1e-6  # never commanded below the floor of the workspace
    assert min(floors) < WORKSPACE_LOW[2] + 0.005  # but brought down to it, not frozen where the step began
    tcp = env.data.site_xpos[env.index.tcp_sites["left"]]
    assert tcp[2] > 0.0  # the grasp centre never went below the table top


def test_bad_actions_raise_or_are_rejected(env):
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(16,\).*got shape \(15,\)"):
        env.step(np.zeros(15))
    with pytest.raises(ValueError, match=r"NaN/inf at indices \[3\]"):
        env.step(np.where(np.arange(16) == 3, np.nan, HOME_STATE))
    rejecting = SaiVLABimanualEnv("put_in_pot", 0, SIZE, SIZE, invalid_action="reject")
    rejecting.reset(seed=0)
    before = rejecting._target.copy()
    *_, info = rejecting.step(np.full(16, np.inf))
    assert info["action_rejected"] and np.array_equal(rejecting._target, before)
    rejecting.close()


def test_physics_divergence_ends_the_episode_with_a_flag(env):
    env.reset(seed=0)
    env.data.qvel[:] = 1e12  # blow the simulation up
    _, _, terminated, _, info = env.step(HOME_STATE)
    assert info["physics_diverged"] and terminated and not info["is_success"]
    observation, _ = env.reset(seed=0)  # and the env is usable again
    assert np.all(np.isfinite(observation["agent_pos"]))


def test_projection_of_the_end_effectors_matches_the_rendered_marker_within_one_pixel():
    env = SaiVLABimanualEnv("put_in_pot", 0, 240, 320)
    env.reset(seed=0)
    target = HOME_STATE.copy()
    target[[0, 3, 8, 11]] += np.radians([10, 8, -12, 6])  # move both hands away from the home pose
    for _ in range(10):
        env.step(target)
    calibration = env.camera_calibration("main")
    # The same robot with a small visual-only marker sphere at each end-effector site, in the env's state.
    model, data = marker_scene(env, radius=0.03)
    segmentation = render_marker_segmentation(model, data, 240, 320)  # (H, W, 2): object id, object type
    for arm in ARMS:
        marker = model.geom(f"{arm}/marker").id
        mask = (segmentation[..., 0] == marker) & (segmentation[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM))
        rows, cols = np.nonzero(mask)
        assert len(rows) > 10, f"{arm} marker not visible"
        rendered = np.array([cols.mean() + 0.5, rows.mean() + 0.5])  # centroid in pixel-centre coordinates
        position = env.data.site_xpos[env.index.tcp_sites[arm]]
        np.testing.assert_allclose(data.geom_xpos[marker], position, atol=1e-9)
        (projected,), (depth,) = project_points(position[None], calibration)
        assert depth > 0
        assert np.abs(projected - rendered).max() < 1.0, (arm, projected, rendered)
    env.close()


def test_forward_kinematics_from_state_matches_the_simulator(env):
    env.reset(seed=0)
    target = HOME_STATE.copy()
    target[[0, 3, 9, 12]] += np.radians([4, -3, -5, 2])
    for _ in range(20):
        observation, *_ = env.step(target)
    poses = forward_kinematics(observation["agent_pos"])
    for arm in ARMS:
        site = env.index.tcp_sites[arm]
        np.testing.assert_allclose(poses[arm]["position"], env.data.site_xpos[site], atol=1e-5)
        np.testing.assert_allclose(poses[arm]["rotation"].flatten(), env.data.site_xmat[site], atol=1e-5)
    batch = forward_kinematics(np.stack([observation["agent_pos"]] * 3))
    assert batch["left"]["position"].shape == (3, 3)
    with pytest.raises(ValueError, match=r"\(16,\) or \(N, 16\)"):
        forward_kinematics(np.zeros(7))


@pytest.mark.parametrize(
    ("suite", "task_id"),
    [
        ("put_in_pot", 0),
        ("put_in_pot", 9),
        ("move_by_distance", 3),
    ],
)
def test_expert_solves_a_sample_of_tasks_smoothly(suite, task_id):
    env = SaiVLABimanualEnv(suite, task_id, 32, 32)
    observation, info = env.reset(seed=1_000_123)
    # Progress at reset: the object rests where it settled, away from both hands.
    assert info["object_displacement"] == 0.0 and info["object_lift"] == 0.0 and info["hand_object_distance"] > 0.1
    expert = ScriptedExpert(env)
    expert.reset()
    previous = observation["agent_pos"].copy()
    commands = [previous]
    closest, lifted = info["hand_object_distance"], 0.0
    for _ in range(env.spec_task.max_steps):
        action = expert.act()
        commands.append(action)
        observation, _, terminated, _, info = env.step(action)
        assert not info["action_clamped"] and not info["workspace_violation"]
        closest, lifted = min(closest, info["hand_object_distance"]), max(lifted, info["object_lift"])
        if terminated:
            break
    assert info["is_success"], info
    assert closest < 0.03  # a grasp centre reached the object (cube half-size 2 cm)
    if suite == "put_in_pot":  # carried over the rim and dropped in: lifted, then moved far from its start
        assert lifted > 0.03 and info["object_displacement"] > 0.1
    else:  # pushed or carried by the commanded distance
        assert abs(info["object_displacement"] - np.linalg.norm(env.spec_task.displacement)) <= MOVE_TOLERANCE
    if suite == "move_by_distance":  # the precision suite reports its position and orientation errors
        assert 0.0 <= info["position_error"] <= MOVE_TOLERANCE and info["orientation_error"] >= 0.0
    steps = np.abs(np.diff(np.array(commands), axis=0))  # (T, 16)
    joint_dims = [i for i in range(16) if i % 8 != 7]
    assert steps[:, joint_dims].max() <= JOINT_STEP + 1e-6  # inside the ternary grid's 1° per step
    assert steps[:, [7, 15]].max() <= GRIPPER_STEP + 1e-6
    env.close()


@pytest.mark.integration  # cloth physics: ~20 s
def test_fold_expert_pinches_a_corner_and_carries_it_over_the_cloth():
    """The mechanism of a fold (expert success per task: benchmarks/results/expert_success.md): a corner is pinched,
    lifted clear of the table and laid on the far side."""
    env = SaiVLABimanualEnv("fold_cloth", 1, 16, 16)
    _, info = env.reset(seed=1_000_321)
    cloth, (_, start, _) = env.spec_task.cloth, env.spec_task.folds[0]
    initial = info["fold_error"]
    expert = ScriptedExpert(env)
    expert.reset()
    highest = 0.0
    for _ in range(env.spec_task.max_steps):
        _, _, terminated, _, info = env.step(expert.act())
        highest = max(highest, float(env.data.flexvert_xpos[cloth.vertex(*start)][2]))
        if terminated:
            break
    assert initial == pytest.approx(cloth.half_extent * 2, abs=0.01)
    assert highest > 0.05  # the pinched corner left the table
    assert info["fold_error"] < 0.5 * initial  # and was laid over the cloth towards its target
    env.close()


@pytest.mark.integration  # cloth physics: ~20 s
def test_fold_expert_folds_the_large_cloth_in_half():
    """A sample of the expert benchmark (fold_cloth/4: 100 % over its 20 seeds): success by the settled fold
    measure, within the 3 cm tolerance."""
    env = SaiVLABimanualEnv("fold_cloth", 4, 16, 16)
    env.reset(seed=1_000_321)
    expert = ScriptedExpert(env)
    expert.reset()
    for _ in range(env.spec_task.max_steps):
        _, _, terminated, truncated, info = env.step(expert.act())
        if terminated or truncated:
            break
    assert info["is_success"] and info["fold_error"] < 0.03, info
    env.close()


def test_tasks_have_instructions_prompts_and_horizons():
    assert [len(TASKS[s]) for s in ("put_in_pot", "move_by_distance", "fold_cloth")] == [10, 10, 5]
    instructions = {t.instruction for suite in TASKS.values() for t in suite}
    assert len(instructions) == 25 - 5  # put_in_pot: 5 objects x 2 placements share an instruction per object
    assert TASKS["move_by_distance"][0].instruction == "move the red cube left by 10 cm"
    assert TASKS["move_by_distance"][0].displacement == (0.0, 0.1)
    with pytest.raises(ValueError, match=r"task ids 0\.\.9"):
        SaiVLABimanualEnv("put_in_pot", 10, SIZE, SIZE)
    with pytest.raises(ValueError, match="Unknown task suite"):
        SaiVLABimanualEnv("fold", 0, SIZE, SIZE)


def test_a_shadow_env_copies_the_state_and_target_and_then_steps_identically():
    env, shadow = SaiVLABimanualEnv("move_by_distance", 0, 16, 16), SaiVLABimanualEnv("move_by_distance", 0, 16, 16)
    observation, _ = env.reset(seed=5)
    shadow.reset(seed=5)
    target = observation["agent_pos"] + 0.02
    for _ in range(3):
        env.step(target)
    shadow.copy_state_from(env)
    np.testing.assert_array_equal(shadow.commanded_target, env.commanded_target)
    ahead, _, _, _, _ = shadow.step(target + 0.01)
    again, _, _, _, _ = env.step(target + 0.01)
    np.testing.assert_array_equal(ahead["agent_pos"], again["agent_pos"])
    with pytest.raises(ValueError, match="same task"):
        SaiVLABimanualEnv("put_in_pot", 0, 16, 16).copy_state_from(env)
