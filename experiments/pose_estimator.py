"""Question: can the object's position and the goal be read from the 64² main view to within ~1 cm?

R1 (`saivla` told the object's pose and the goal) keeps 77 % of put_in_pot when both are told 1 cm off and 53 % at
2 cm (`pose_probe_r1_anneal_estimator_error.md`); every end-to-end pixel run sits at 0–13 %. This experiment trains
`lerobot_saivla.estimator.StateEstimator` (a small CNN with a spatial soft-argmax) alone on a dataset's main view
against its recorded environment state (object position, quaternion, goal position: `saivla generate
--environment-state`), holding out every tenth episode, and reports the held-out error per suite: object position
(3-D and horizontal), goal (horizontal) and yaw, also split by whether the object is lifted (in the hand, partly
hidden). The frames are decoded once into memory (PyAV, the dataset's own videos), so a training sample costs only
the estimator's own step.

    python -m experiments.pose_estimator --dataset-root data/ee_64v --steps 3000 --batch-size 128 \\
        --name pose_estimator_ee_64v --save-dir $RUNS/pose_estimator
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from benchmarks.report import EXPERIMENT_RESULTS, command_line, write_report
from lerobot_saivla.estimator import StateEstimator, save_estimator, to_batch
from lerobot_saivla.robot.kinematics import quaternion_yaw

CAMERA = "observation.images.main"
LIFT_M = 0.02  # object this far above its episode's first height counts as lifted (as experiments/set_down.py)
STD_FLOOR = 0.05  # the targets' normalization: near-constant quaternion components are not blown up


def decode_views(dataset_root: Path) -> np.ndarray:
    """(N, H, W, 3) uint8, every frame of the main view in dataset index order: decoded from the dataset's videos
    file by file (PyAV), or read through `LeRobotDataset` when it stores images."""
    import av
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata("local/unused", root=dataset_root)
    if CAMERA not in meta.video_keys:
        dataset = LeRobotDataset(meta.repo_id, root=dataset_root)
        return np.stack([(dataset[i][CAMERA].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
                         for i in range(len(dataset))])  # fmt: skip
    episodes = meta.episodes
    files: dict[Path, list[np.ndarray]] = {}
    frames = []
    for position in range(len(episodes)):
        row = episodes[position]
        path = dataset_root / meta.get_video_file_path(position, CAMERA)
        if path not in files:
            with av.open(str(path)) as container:
                files = {path: [frame.to_ndarray(format="rgb24") for frame in container.decode(video=0)]}
        start = round(float(row[f"videos/{CAMERA}/from_timestamp"]) * meta.fps)
        frames.extend(files[path][start : start + int(row["length"])])
    return np.stack(frames)


def load_frames(dataset_root: Path) -> dict:
    """Views (N, H, W, 3) uint8, environment state (N, 10), episode index (N,), suite per episode, lifted (N,)."""
    from lerobot.utils.constants import OBS_ENV_STATE

    from lerobot_saivla.utils.dataset import dataset_metadata, load_episode_columns, load_saivla_meta

    try:
        columns = load_episode_columns(dataset_root, [OBS_ENV_STATE])
    except KeyError as error:
        raise SystemExit(f"{dataset_root} has no '{OBS_ENV_STATE}' column ({error}); generate the dataset with "
                         "`saivla generate --environment-state`.") from error  # fmt: skip
    suites = {int(e["episode_index"]): e["suite"] for e in load_saivla_meta(dataset_root)["episodes"]}
    states = [episode.numpy().astype(np.float32) for episode in columns[OBS_ENV_STATE]]
    order = [int(index) for index in dataset_metadata(dataset_root).episodes["episode_index"]]  # the columns' order
    episode_of = np.concatenate([np.full(len(s), i) for i, s in zip(order, states, strict=True)])
    lifted = np.concatenate([s[:, 2] > s[0, 2] + LIFT_M for s in states])
    views = decode_views(dataset_root)
    if len(views) != len(episode_of):
        raise SystemExit(f"{dataset_root}: {len(views)} video frames but {len(episode_of)} data rows.")
    return {"views": views, "state": np.concatenate(states), "episode": episode_of, "suites": suites,
            "lifted": lifted}  # fmt: skip


def reach_frames(dataset_root: Path, episodes: int, seed: int, targets: int = 3, steps_per_target: int = 30,
                 every: int = 3) -> dict:  # fmt: skip
    """Frames that separate the hands from the object: in each episode (the dataset's tasks in turn, fresh seeds) both
    arms reach ``targets`` random end-effector poses in turn (positions and hand openings uniform within the
    dataset's recorded state range, the wrist's yaw within its range, the home tilt), ``steps_per_target`` control
    steps each under the env's own speed bounds and safety, a frame every ``every`` steps with the sim's environment
    state as its label. No expert: the object stays where it was placed unless a hand knocks it."""
    from tqdm import tqdm

    from lerobot_saivla.envs.bimanual_env import SaiVLABimanualEnv
    from lerobot_saivla.robot.model import EE_HAND_INDEX, EE_POSITION_SLICES, EE_ROTATION_SLICES
    from lerobot_saivla.rollout import run_episode
    from lerobot_saivla.utils.dataset import dataset_metadata, load_saivla_meta

    meta = dataset_metadata(dataset_root)
    low = np.asarray(meta.stats["observation.state"]["min"], dtype=np.float64)
    high = np.asarray(meta.stats["observation.state"]["max"], dtype=np.float64)
    if len(low) != 14:
        raise SystemExit(f"--reach-episodes needs an end-effector dataset (14-D state), {dataset_root} has {len(low)}.")
    tasks = sorted({(e["suite"], int(e["task_id"])) for e in load_saivla_meta(dataset_root)["episodes"]})
    height, width = meta.features[CAMERA]["shape"][:2]
    rng = np.random.default_rng(seed)
    envs = {}
    views, states, episode_of = [], [], []

    def random_target(current: np.ndarray) -> np.ndarray:
        target = np.asarray(current, dtype=np.float64).copy()
        for arm, position in EE_POSITION_SLICES.items():
            target[position] = rng.uniform(low[position], high[position])
            rotation = EE_ROTATION_SLICES[arm]
            target[rotation] = [0.0, 0.0, rng.uniform(low[rotation][2], high[rotation][2])]
            target[EE_HAND_INDEX[arm]] = rng.uniform(0.0, high[EE_HAND_INDEX[arm]])
        return target.astype(np.float32)

    for episode in tqdm(range(episodes), desc="reach frames", unit="ep"):
        suite, task_id = tasks[episode % len(tasks)]
        if (suite, task_id) not in envs:
            envs[suite, task_id] = SaiVLABimanualEnv(suite, task_id, height, width, environment_state=True,
                                                     action_mode="end_effector")  # fmt: skip
        target = {}

        def act(env, observation, step, target=target):
            if step % steps_per_target == 0:  # the next pose to reach, from where the arms are
                target["pose"] = random_target(observation["agent_pos"])
            return target["pose"]

        def record(transition, episode=episode):
            if transition.step % every == 0:
                after = transition.next_observations[0]
                views.append(np.asarray(after["pixels"]["main"]))
                states.append(np.asarray(after["environment_state"], dtype=np.float32))
                episode_of.append(-1 - episode)  # negative: not a dataset episode

        run_episode(envs[suite, task_id], act, 20_000_000 + seed * 100_000 + episode,
                    max_steps=targets * steps_per_target, observers=[record])  # fmt: skip
    for env in envs.values():
        env.close()
    return {"views": np.stack(views), "state": np.stack(states), "episode": np.asarray(episode_of)}


def policy_frames(tasks: list[tuple[str, int]], image_size: tuple[int, int], episodes: int, seed: int,
                  policy_path: str, estimator: Path, every: int = 3, max_steps: int | None = None) -> dict:  # fmt: skip
    """Frames of the estimator's own closed loop: a pose-given checkpoint (``policy_path``) told ``estimator``'s
    reading of each (H, W) main view plays ``tasks`` in turn, fresh seeds, each for its horizon (or ``max_steps``); a
    frame every ``every`` steps with the sim's environment state as its label. Where the estimate leads the policy (a
    carry of the object in the hand, a miss with the hand beside it) is where the estimator must be right at inference,
    and the expert's demonstrations rarely go there: the estimator's DAgger."""
    from tqdm import tqdm

    from experiments.pose_probe import PoseEstimate
    from lerobot_saivla.envs.bimanual_env import SaiVLABimanualEnv
    from lerobot_saivla.eval.runner import PolicyDriver
    from lerobot_saivla.rollout import run_episode

    height, width = image_size
    estimate = PoseEstimate(estimator)
    envs, drivers = {}, {}
    views, states, episode_of = [], [], []
    successes = 0
    for episode in (bar := tqdm(range(episodes), desc="closed-loop frames", unit="ep")):
        suite, task_id = tasks[episode % len(tasks)]
        if (suite, task_id) not in envs:
            envs[suite, task_id] = SaiVLABimanualEnv(suite, task_id, height, width, environment_state=True,
                                                     action_mode="end_effector")  # fmt: skip
        if suite not in drivers:
            drivers[suite] = PolicyDriver(policy_path, suite, (height, width))
        driver, env = drivers[suite], envs[suite, task_id]

        def act(env, observation, step, driver=driver):
            return driver.act(env, {**observation, "environment_state": estimate(observation["pixels"]["main"])})

        def record(transition, episode=episode):
            if transition.step % every == 0:
                after = transition.next_observations[0]
                views.append(np.asarray(after["pixels"]["main"]))
                states.append(np.asarray(after["environment_state"], dtype=np.float32))
                episode_of.append(-1_000_000 - episode)  # negative: not a dataset episode (nor a reach one)

        horizon = min(env.spec_task.max_steps, max_steps or env.spec_task.max_steps)
        result = run_episode(env, act, 30_000_000 + seed * 100_000 + episode, max_steps=horizon,
                             reset=lambda env, driver=driver: driver.reset(), observers=[record])  # fmt: skip
        successes += bool(result.info.get("is_success", False))
        bar.set_postfix(success=f"{successes}/{episode + 1}")
    for env in envs.values():
        env.close()
    return {"views": np.stack(views), "state": np.stack(states), "episode": np.asarray(episode_of),
            "successes": successes}  # fmt: skip


def add_frames(frames: dict, extra: dict) -> None:
    """Append ``extra``'s frames (views, state, negative episode ids) to ``frames`` as training frames, not lifted."""
    frames["lifted"] = np.concatenate([frames["lifted"], np.zeros(len(extra["state"]), dtype=bool)])
    for key in ("views", "state", "episode"):
        frames[key] = np.concatenate([frames[key], extra[key]])


def policy_tasks(specs: list[str]) -> list[tuple[str, int]]:
    """``--policy-tasks`` (the project's task lists: ``put_in_pot:0,1,2``, a bare suite for all its tasks) → (suite,
    task id) pairs."""
    from lerobot_saivla.recording.generate import parse_task_list

    try:
        suites, _ = parse_task_list(specs)
    except ValueError as error:
        raise SystemExit(f"--policy-tasks: {error}") from None
    return [(suite, task_id) for suite, ids in suites.items() for task_id in ids]


def errors(predicted: np.ndarray, truth: np.ndarray) -> dict[str, np.ndarray]:
    """Per-frame errors (cm, degrees) of (N, 10) physical environment states."""
    yaw = lambda q: np.array([quaternion_yaw(v) for v in q])  # noqa: E731
    yaw_error = np.degrees(np.angle(np.exp(1j * (yaw(predicted[:, 3:7]) - yaw(truth[:, 3:7])))))
    return {
        "object_cm": 100 * np.linalg.norm(predicted[:, 0:3] - truth[:, 0:3], axis=1),
        "object_xy_cm": 100 * np.linalg.norm(predicted[:, 0:2] - truth[:, 0:2], axis=1),
        "goal_xy_cm": 100 * np.linalg.norm(predicted[:, 7:9] - truth[:, 7:9], axis=1),
        "yaw_deg": np.abs(yaw_error),
    }


@torch.no_grad()
def predict(model: StateEstimator, views: np.ndarray, mean: torch.Tensor, std: torch.Tensor) -> np.ndarray:
    model.eval()
    out = [model(to_batch(views[i : i + 512])) * std + mean for i in range(0, len(views), 512)]
    model.train()
    return torch.cat(out).numpy()


def main(argv: list[str] | None = None) -> dict:
    from tqdm import tqdm

    from lerobot_saivla.utils.dataset import load_saivla_meta

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset-root", type=Path, required=True)
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--batch-size", type=int, default=128)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--eval-every", type=int, default=500)
    parser.add_argument(
        "--reach-episodes",
        type=int,
        default=0,
        help="Add frames of this many random-reaching episodes (`reach_frames`) to the training set.",
    )
    parser.add_argument(
        "--policy-episodes",
        type=int,
        default=0,
        help="Add frames of this many closed-loop episodes (`policy_frames`: --policy-path told --policy-estimator).",
    )
    parser.add_argument("--policy-path", default=None, help="A pose-given checkpoint, for --policy-episodes.")
    parser.add_argument("--policy-estimator", type=Path, default=None, help="The estimator it is told, a safetensors.")
    parser.add_argument("--policy-tasks", nargs="+", default=None,
                        help="Task lists, e.g. put_in_pot:0,1,2 move_by_distance (default: the dataset's)")  # fmt: skip
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--save-dir", type=Path, default=None, help="Write the estimator's weights and stats here.")
    parser.add_argument("--output-dir", type=Path, default=EXPERIMENT_RESULTS)
    parser.add_argument("--name", default="pose_estimator")
    args = parser.parse_args(argv)
    if args.policy_episodes and (args.policy_path is None or args.policy_estimator is None):
        parser.error("--policy-episodes needs --policy-path (a pose-given checkpoint) and --policy-estimator.")
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)

    start = time.process_time()
    frames = load_frames(args.dataset_root)
    decode_cpu_s = time.process_time() - start
    episodes = np.unique(frames["episode"])
    held_out = set(episodes[::10].tolist())
    reach_cpu_s = policy_cpu_s = 0.0
    policy_successes = 0
    if args.reach_episodes:
        start = time.process_time()
        add_frames(frames, reach_frames(args.dataset_root, args.reach_episodes, args.seed))
        reach_cpu_s = time.process_time() - start
    if args.policy_episodes:
        start = time.process_time()
        tasks = policy_tasks(args.policy_tasks or []) or sorted(
            {(e["suite"], int(e["task_id"])) for e in load_saivla_meta(args.dataset_root)["episodes"]}
        )
        closed_loop = policy_frames(tasks, tuple(frames["views"].shape[1:3]), args.policy_episodes, args.seed,
                                    args.policy_path, args.policy_estimator)  # fmt: skip
        policy_successes = closed_loop.pop("successes")
        add_frames(frames, closed_loop)
        policy_cpu_s = time.process_time() - start
    val = np.isin(frames["episode"], list(held_out))  # demonstration episodes only: the reach frames all train
    train_index = np.flatnonzero(~val)
    state = torch.from_numpy(frames["state"])
    mean = state[train_index].mean(0)
    std = state[train_index].std(0).clamp_min(STD_FLOOR)
    targets = (state - mean) / std
    model = StateEstimator(tuple(frames["views"].shape[1:3]), state.shape[1])
    optimizer = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=1e-4)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimizer, args.lr, total_steps=args.steps, pct_start=0.05)
    generator = np.random.default_rng(args.seed)
    val_index = np.flatnonzero(val)
    probe = val_index[:: max(1, len(val_index) // 2000)]  # a fixed subset for the curve
    curve = []
    train_start = time.process_time()
    bar = tqdm(range(1, args.steps + 1), desc="estimator", unit="step")
    for step in bar:
        batch = generator.choice(train_index, args.batch_size)
        loss = F.smooth_l1_loss(model(to_batch(frames["views"][batch])), targets[batch], beta=0.1)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        schedule.step()
        if step % args.eval_every == 0 or step == args.steps:
            error = errors(predict(model, frames["views"][probe], mean, std), frames["state"][probe])
            point = {"step": step, "samples": step * args.batch_size, "cpu_s": time.process_time() - train_start,
                     **{k: float(np.median(v)) for k, v in error.items()}}  # fmt: skip
            curve.append(point)
            bar.set_postfix(obj=f"{point['object_xy_cm']:.2f}cm", goal=f"{point['goal_xy_cm']:.2f}cm")
    train_cpu_s = time.process_time() - train_start

    error = errors(predict(model, frames["views"][val_index], mean, std), frames["state"][val_index])
    suites = np.array([frames["suites"][int(e)] for e in frames["episode"][val_index]])
    lifted = frames["lifted"][val_index]
    rows = []
    for suite in sorted(set(suites)):
        for phase, mask in (("all", np.ones_like(lifted)), ("object on the table", ~lifted), ("object lifted", lifted)):
            select = (suites == suite) & mask
            if select.any():
                rows.append({"suite": suite, "phase": phase, "frames": int(select.sum()),
                             **{f"{k}_median": float(np.median(v[select])) for k, v in error.items()},
                             **{f"{k}_p90": float(np.quantile(v[select], 0.9)) for k, v in error.items()}})  # fmt: skip
    if args.save_dir is not None:
        args.save_dir.mkdir(parents=True, exist_ok=True)
        save_estimator(args.save_dir / "estimator.safetensors", model, mean, std)
    n_params = sum(p.numel() for p in model.parameters())
    lines = [
        f"# {args.name}: the environment state read from the main view",
        "",
        f"Command: `{command_line()}`  ",
        f"`StateEstimator` ({n_params / 1e3:.0f} k parameters), {args.steps} steps × batch {args.batch_size} "
        f"({args.steps * args.batch_size:.2e} samples), {train_cpu_s / 60:.1f} CPU-min on {args.threads} thread(s) "
        f"(decoding the views: {decode_cpu_s:.0f} CPU-s)"
        + (
            f"; training set plus {int(((frames['episode'] < 0) & (frames['episode'] > -1_000_000)).sum())} frames "
            f"of {args.reach_episodes} random-reaching episodes ({reach_cpu_s / 60:.1f} CPU-min)"
            if args.reach_episodes
            else ""
        )
        + (
            f"; plus {int((frames['episode'] <= -1_000_000).sum())} closed-loop frames of {args.policy_episodes} "
            f"episodes of `{args.policy_path}` told `{args.policy_estimator}`'s reading ({policy_successes} "
            f"successes; {policy_cpu_s / 60:.1f} CPU-min)"
            if args.policy_episodes
            else ""
        )
        + f". Held out: every tenth episode ({len(held_out)} of "
        f"{len(episodes)}, {len(val_index)} frames); errors on all their frames, median / 90th percentile; "
        f"lifted: the object {100 * LIFT_M:g} cm or more above its first height.",
        "",
        "| suite | frames | object 3-D cm | object horizontal cm | goal horizontal cm | yaw ° |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for row in rows:
        cells = " | ".join(f"{row[f'{k}_median']:.2f} / {row[f'{k}_p90']:.2f}" for k in error)
        lines.append(f"| {row['suite']} ({row['phase']}) | {row['frames']} | {cells} |")
    lines += ["", "Learning curve (median over a fixed subset of the held-out frames):", "",
              "| step | samples | CPU-min | object horizontal cm | goal horizontal cm | yaw ° |",
              "| --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    for point in curve:
        lines.append(f"| {point['step']} | {point['samples']:.1e} | {point['cpu_s'] / 60:.1f} | "
                     f"{point['object_xy_cm']:.2f} | {point['goal_xy_cm']:.2f} | {point['yaw_deg']:.1f} |")  # fmt: skip
    report = {"command": command_line(), "dataset_root": str(args.dataset_root), "steps": args.steps,
              "batch_size": args.batch_size, "parameters": n_params, "train_cpu_s": train_cpu_s,
              "decode_cpu_s": decode_cpu_s, "reach_episodes": args.reach_episodes, "reach_cpu_s": reach_cpu_s,
              "policy_episodes": args.policy_episodes, "policy_successes": policy_successes,
              "policy_cpu_s": policy_cpu_s,
              "held_out_episodes": sorted(int(e) for e in held_out), "rows": rows,
              "curve": curve}  # fmt: skip
    write_report(args.output_dir, args.name, report, "\n".join(lines) + "\n")
    return report


if __name__ == "__main__":
    main()
