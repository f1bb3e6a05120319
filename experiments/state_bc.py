"""Question: given perfect perception (the object's pose instead of images), can behaviour cloning learn these tasks
from these demonstrations, and with how many samples?

Result: yes, with ~10⁶ samples: after 5 000 steps at batch 256 (1.3 M samples, 63 CPU-s) an MLP succeeds in 80 % of
the put_in_pot and 37 % of the move_by_distance episodes (closest approach 0.8 / 0.4 cm; experiments/results/
state_bc.md); at the ~2 × 10⁴ samples a vision policy sees in 74 CPU-minutes (batch 8, 2 400 steps) 0 % and about the
blind mean trajectory (state_bc_batch8.md); the first successes appear at ~10⁵ samples (batch 32: 23 / 17 % after
320 k, state_bc_batch32.md).

    python -m experiments.state_bc --dataset-root $RUNS/priv_256 --tasks put_in_pot:0,1,2 move_by_distance:0,1,2 \
        --eval-at-steps 1000 5000 20000 --episodes 10

Privileged low-dimensional behaviour cloning: how learnable the tasks are from the robot state and the object's pose.

An MLP reads the robot state (16), the privileged environment state (object pose + goal, 10; `saivla generate
--environment-state`) and the task as a one-hot, and predicts the next K = 20 actions as offsets from the measured
state; it is trained with an L1 loss (as ACT) on one CPU thread and executed closed loop, re-planning every
``--n-action-steps`` steps, on the evaluation seeds of `saivla eval` (run r, episode e → seed 1000·r + e). No images:
it bounds what perfect perception could give behaviour cloning on these demonstrations at a small compute budget.
The peer, in the same run on the same seeds: the observation-blind mean trajectory of `experiments.blind_replay`
(the level the trained vision policies end at).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from benchmarks.report import EXPERIMENT_RESULTS, command_line, write_report
from experiments.blind_replay import mean_trajectory, median_or_none, run_controller, run_episode, task_actions

os.environ.setdefault("MUJOCO_GL", "egl")

METRICS = ("position_error", "closest_approach", "object_moved", "object_lifted")


def load_frames(dataset_root: Path, chunk: int) -> dict:
    """Per frame: state (N, D), environment state (N, 10), task index (N,) and the next ``chunk`` actions minus the
    state (N, chunk, D; an episode's last action repeated past its end), with the task list. D = 16 joint targets,
    or 14 in the end-effector action mode (the state then carries the same end-effector quantities)."""
    from lerobot.utils.constants import OBS_ENV_STATE, OBS_STATE

    from lerobot_saivla.utils.dataset import load_episode_columns, load_saivla_meta

    try:
        columns = load_episode_columns(dataset_root, [OBS_STATE, OBS_ENV_STATE, "action"])
    except KeyError as error:
        raise SystemExit(
            f"{dataset_root} has no '{OBS_ENV_STATE}' column ({error}); generate the dataset with "
            "`saivla generate --environment-state`."
        ) from error
    task_of = {
        int(e["episode_index"]): (e["suite"], int(e["task_id"])) for e in load_saivla_meta(dataset_root)["episodes"]
    }
    tasks = sorted(set(task_of.values()))
    states, env_states, task_ids, targets = [], [], [], []
    for episode_index, state, env_state, action in zip(  # load_episode_columns: episodes in index order
        sorted(task_of), columns[OBS_STATE], columns[OBS_ENV_STATE], columns["action"], strict=True
    ):
        length = len(action)
        index = np.minimum(np.arange(length)[:, None] + np.arange(chunk)[None], length - 1)  # (T, K)
        targets.append(action.numpy()[index] - state.numpy()[:, None])  # (T, K, D)
        states.append(state.numpy())
        env_states.append(env_state.numpy())
        task_ids.append(np.full(length, tasks.index(task_of[episode_index])))
    return {"state": np.concatenate(states), "env_state": np.concatenate(env_states),
            "task": np.concatenate(task_ids), "target": np.concatenate(targets), "tasks": tasks}  # fmt: skip


class StateMLP(nn.Module):
    """(state, environment state, task one-hot) → (K, D) action offsets; inputs and outputs standardised with the
    training set's statistics (buffers, so a saved module is self-contained)."""

    def __init__(self, frames: dict, chunk: int, hidden: int, layers: int) -> None:
        super().__init__()
        inputs = np.concatenate([frames["state"], frames["env_state"]], axis=1)
        self.chunk, self.num_tasks, self.action_dim = chunk, len(frames["tasks"]), frames["target"].shape[-1]
        self.register_buffer("in_mean", torch.tensor(inputs.mean(0), dtype=torch.float32))
        self.register_buffer("in_std", torch.tensor(inputs.std(0) + 1e-6, dtype=torch.float32))
        self.register_buffer("out_mean", torch.tensor(frames["target"].mean(0), dtype=torch.float32))  # (K, D)
        self.register_buffer("out_std", torch.tensor(frames["target"].std(0) + 1e-6, dtype=torch.float32))
        width = inputs.shape[1] + self.num_tasks
        blocks: list[nn.Module] = []
        for _ in range(layers):
            blocks += [nn.Linear(width, hidden), nn.GELU()]
            width = hidden
        self.net = nn.Sequential(*blocks, nn.Linear(width, chunk * self.action_dim))

    def forward(self, state: torch.Tensor, env_state: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        """(B, D), (B, 10), (B,) task indices → standardised offsets (B, K, D)."""
        features = (torch.cat([state, env_state], dim=1) - self.in_mean) / self.in_std
        one_hot = nn.functional.one_hot(task, self.num_tasks).float()
        return self.net(torch.cat([features, one_hot], dim=1)).view(-1, self.chunk, self.action_dim)

    @torch.no_grad()
    def plan(self, state: np.ndarray, env_state: np.ndarray, task: int) -> np.ndarray:
        """(K, D) absolute targets for one observation."""
        as_tensor = lambda x: torch.as_tensor(x, dtype=torch.float32)[None]  # noqa: E731
        offsets = self(as_tensor(state), as_tensor(env_state), torch.tensor([task]))[0]
        return (offsets * self.out_std + self.out_mean).numpy() + state[None]


def train(model: StateMLP, frames: dict, steps: int, batch_size: int, lr: float, generator: torch.Generator,
          optimizer=None) -> tuple[torch.optim.Optimizer, list[float]]:  # fmt: skip
    """``steps`` Adam steps of the L1 loss on standardised offsets; returns the optimizer and the losses."""
    tensors = {k: torch.as_tensor(frames[k]) for k in ("state", "env_state", "task", "target")}
    target = (tensors["target"].float() - model.out_mean) / model.out_std
    optimizer = optimizer or torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
    losses = []
    for _ in range(steps):
        index = torch.randint(len(target), (batch_size,), generator=generator)
        prediction = model(tensors["state"][index].float(), tensors["env_state"][index].float(),
                           tensors["task"][index].long())  # fmt: skip
        loss = nn.functional.l1_loss(prediction, target[index])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    return optimizer, losses


def run_closed_loop(model: StateMLP, env, task: int, seed: int, n_action_steps: int, max_steps: int) -> dict:
    """One episode: plan K targets from the observation, execute the first ``n_action_steps``, re-plan. Metrics as
    `saivla eval` folds them (success, position error, progress short of success)."""
    plan = None  # (K, D) targets of the latest plan

    def act(env, observation: dict, step: int) -> np.ndarray:
        nonlocal plan
        if step % n_action_steps == 0:
            plan = model.plan(observation["agent_pos"], observation["environment_state"], task)
        return plan[step % n_action_steps]

    return run_controller(env, seed, act, max_steps)


def _row(suite: str, task_id: int, controller: str, results: list[dict], **extra) -> dict:
    return {"suite": suite, "task_id": task_id, "controller": controller, **extra, "episodes": len(results),
            "success": statistics.mean(r["success"] for r in results),
            **{key: median_or_none([r.get(key) for r in results]) for key in METRICS}}  # fmt: skip


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset-root", type=Path, required=True, help="A `saivla generate --environment-state` set.")
    parser.add_argument("--tasks", nargs="+", default=["put_in_pot:0,1,2", "move_by_distance:0,1,2"],
                        help="SUITE:ID,ID,... as for `saivla eval` (tasks the dataset holds).")  # fmt: skip
    parser.add_argument(
        "--eval-at-steps",
        type=int,
        nargs="+",
        default=[500, 2000, 5000],
        help="Training steps (increasing) after which the MLP is evaluated: a learning curve.",
    )
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--hidden", type=int, default=512)
    parser.add_argument("--layers", type=int, default=3)
    parser.add_argument("--chunk-size", type=int, default=20, help="K: actions predicted per plan.")
    parser.add_argument("--n-action-steps", type=int, default=10, help="Actions executed before re-planning.")
    parser.add_argument("--runs", type=int, default=1)
    parser.add_argument("--episodes", type=int, default=10, help="Per task and run (seeds 1000·run + episode).")
    parser.add_argument(
        "--episode-length",
        type=int,
        default=None,
        help="Horizon override of the MLP's episodes (smoke runs; the blind peer keeps the task's).",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output-dir", type=Path, default=EXPERIMENT_RESULTS)
    parser.add_argument("--name", default="state_bc")
    args = parser.parse_args(argv)
    if sorted(args.eval_at_steps) != args.eval_at_steps or args.eval_at_steps[0] < 1:
        parser.error(f"--eval-at-steps must be increasing positive step counts, got {args.eval_at_steps}.")
    if not 1 <= args.n_action_steps <= args.chunk_size:
        parser.error(f"--n-action-steps must be in 1..--chunk-size ({args.chunk_size}), got {args.n_action_steps}.")

    from tqdm import tqdm

    from lerobot_saivla.envs.bimanual_env import SaiVLABimanualEnv
    from lerobot_saivla.envs.tasks import get_task
    from lerobot_saivla.recording.generate import parse_task_list
    from lerobot_saivla.robot.model import action_mode_of

    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    frames = load_frames(args.dataset_root, args.chunk_size)
    tasks = [(suite, i) for suite, ids in parse_task_list(args.tasks)[0].items() for i in ids]
    missing = [task for task in tasks if task not in frames["tasks"]]
    if missing:
        raise SystemExit(f"{args.dataset_root} has no episode of {missing}; it has {frames['tasks']}.")
    model = StateMLP(frames, args.chunk_size, args.hidden, args.layers)
    generator = torch.Generator().manual_seed(args.seed)
    seeds = [1000 * run + episode for run in range(args.runs) for episode in range(args.episodes)]
    action_dim = frames["target"].shape[-1]
    action_mode = action_mode_of(action_dim)  # as `saivla eval` infers it
    envs = {task: SaiVLABimanualEnv(*task, 16, 16, environment_state=True, action_mode=action_mode)
            for task in tasks}  # no image is read  # fmt: skip
    horizon = {task: args.episode_length or get_task(*task).max_steps for task in tasks}

    demos = task_actions(args.dataset_root)
    rows, curve, optimizer, trained, cpu_s, losses = [], [], None, 0, 0.0, []
    for task in tasks:  # the peer on the same seeds
        mean = mean_trajectory(demos[task], get_task(*task).max_steps)[: horizon[task]]
        rows.append(_row(*task, "mean_trajectory", [run_episode(*task, seed, mean, envs[task]) for seed in seeds]))
    for steps in args.eval_at_steps:
        start = time.process_time()
        model.train()
        optimizer, new_losses = train(model, frames, steps - trained, args.batch_size, args.lr, generator, optimizer)
        cpu_s += time.process_time() - start
        losses += new_losses
        trained = steps
        model.eval()
        point = {"step": steps, "train_cpu_s": round(cpu_s, 1), "loss": statistics.mean(losses[-100:])}
        for task in tqdm(tasks, desc=f"state_bc eval @ step {steps}"):
            results = [run_closed_loop(model, envs[task], frames["tasks"].index(task), seed, args.n_action_steps,
                                       horizon[task]) for seed in seeds]  # fmt: skip
            rows.append(_row(*task, "state_mlp", results, **point))
        curve.append(point)
    for env in envs.values():
        env.close()

    def cm(value):
        return "–" if value is None else f"{100 * value:.1f}"

    suites = list(dict.fromkeys(suite for suite, _ in tasks))
    summary = []
    for suite in suites:
        blind = [r for r in rows if r["suite"] == suite and r["controller"] == "mean_trajectory"]
        for point in curve:
            mine = [r for r in rows if r["suite"] == suite and r.get("step") == point["step"]]
            approach = statistics.mean(r["closest_approach"] for r in mine)
            blind_approach = statistics.mean(r["closest_approach"] for r in blind)
            summary.append({"suite": suite, **point, "success": statistics.mean(r["success"] for r in mine),
                            "blind_success": statistics.mean(r["success"] for r in blind),
                            "closest_approach": approach, "blind_closest_approach": blind_approach,
                            "approach_ratio_to_blind": approach / blind_approach})  # fmt: skip
    lines = [
        f"# {args.name}: behaviour cloning from the robot state + the object's pose (no images)",
        "",
        f"Command: `{command_line()}`  ",
        f"Dataset `{args.dataset_root}` ({len(frames['state'])} frames); MLP {args.layers} × {args.hidden} (GELU) on "
        f"state ({action_dim}) + environment state (10) + task one-hot → the next K = {args.chunk_size} actions "
        f"({action_mode} action mode) as offsets "
        f"from the state, L1 loss, AdamW lr {args.lr}, batch {args.batch_size}, one CPU thread; closed loop "
        f"re-planning every {args.n_action_steps} steps. {args.runs} run(s) × {args.episodes} episodes per task "
        "(seeds 1000·run + episode, as `saivla eval`); medians over the episodes. Peer on the same seeds: the "
        "observation-blind mean trajectory (`blind_replay.py`).",
        "",
        "| suite | training step | train CPU-s | L1 loss | success % | blind success % | closest approach cm | "
        "blind cm | ratio to blind |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for s in summary:
        lines.append(
            f"| {s['suite']} | {s['step']} | {s['train_cpu_s']:.0f} | {s['loss']:.3f} | {100 * s['success']:.0f} | "
            f"{100 * s['blind_success']:.0f} | {cm(s['closest_approach'])} | {cm(s['blind_closest_approach'])} | "
            f"{s['approach_ratio_to_blind']:.2f} |"
        )
    lines += ["", "| task | controller | step | success % | position error cm | closest approach cm | object moved cm "
              "| object lifted cm |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    for row in rows:
        lines.append(
            f"| {row['suite']}/{row['task_id']} | {row['controller']} | {row.get('step', '–')} | "
            f"{100 * row['success']:.0f} | {cm(row['position_error'])} | {cm(row['closest_approach'])} | "
            f"{cm(row['object_moved'])} | {cm(row['object_lifted'])} |"
        )
    report = {"command": command_line(), "config": {k: str(v) if isinstance(v, Path) else v for k, v in
              vars(args).items()}, "action_mode": action_mode, "curve": curve, "summary": summary,
              "rows": rows}  # fmt: skip
    write_report(args.output_dir, args.name, report, "\n".join(lines) + "\n")
    return report


if __name__ == "__main__":
    main()
