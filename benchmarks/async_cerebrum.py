"""Per-control-step latency of `saivla` with a synchronous Cerebrum (the paper's schedule) and an asynchronous one
(`async_cerebrum`: computed in a background thread, the last context reused meanwhile), next to LeRobot ACT, on
the sim at its control rate (20 Hz; paper §Method "Dual-frequency scheduling", §Complexity and Latency).

The Cerebrum has a realistic cost for this CPU: the random-weight Qwen3-VL-2B-shaped model of cache_speed.md,
in two settings:
  - injected: the checkpoint's own (embedded) Cerebrum plus a sleep equal to the 2B-shaped model's call time,
    measured in this run: a Cerebrum on another device (a GPU, a server), costing the control CPU nothing;
  - on the CPU: the 2B-shaped model really runs on the same views and prompt, on the same cores as the Cerebellum
    (its features are dropped; the checkpoint's own Cerebrum feeds the Pons it was trained with).
The loop is paced at the control rate: a step whose policy call (preprocessing + `select_action` + postprocessing)
takes longer than 1/fps misses its deadline, and the robot holds its last target meanwhile. ACT (LeRobot's
defaults, random weights, the same camera and state) is timed on the same observations; its actions are not sent
(the robot holds still).

Success with that latency (``--success-checkpoint``, the best committed checkpoint until a shipped one exists): the
same scenes with the synchronous schedule and with the asynchronous one whose context arrives ⌈call time · fps⌉
control steps after it was requested — in simulated time (`ContextSchedule(latency_steps=…)`), as the sim waits
for the policy and wall-clock latency would not age the context there.

    python -m benchmarks.async_cerebrum --output-dir benchmarks/results

``--success-only`` re-measures just that success table (e.g. for a newly shipped checkpoint) with the Cerebrum call
time of the report already in ``--output-dir``, keeping its timing rows (which want a machine to themselves):

    python -m benchmarks.async_cerebrum --success-only --success-checkpoint pretrained/saivla-bimanual-sim \
        --success-tasks put_in_pot:0,1,2 move_by_distance:0,1,2
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shutil
import statistics
import tempfile
import threading
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from benchmarks.report import BENCHMARK_RESULTS, REPO, command_line, write_report

DEFAULT_CHECKPOINT = REPO / "pretrained" / "ladder-r2-pixels-ee" / "pretrained_model"
SUCCESS_CHECKPOINT = REPO / "pretrained" / "ladder-r1-pose-ee-swa" / "pretrained_model"
CEREBRUM_2B = "Qwen3-VL-2B-shaped (random weights)"


class DelayedCerebrum(nn.Module):
    """A Cerebrum with a deployment's latency: each call first waits for ``gate`` (if given; a test's "blocks until
    released"), sleeps ``delay_s`` and runs ``extra`` on the same inputs (a bigger VLM whose cost is real, its output
    dropped), then returns ``cerebrum``'s features."""

    def __init__(self, cerebrum: nn.Module, delay_s: float = 0.0, gate: threading.Event | None = None,
                 extra: nn.Module | None = None) -> None:  # fmt: skip
        super().__init__()
        self.cerebrum = cerebrum
        self.hidden_size = cerebrum.hidden_size
        self.delay_s = delay_s
        self.gate = gate
        self.extra = [extra] if extra is not None else []  # not a submodule: never moved with the policy
        self.calls = 0

    def forward(self, images, tasks, prompts=None):
        if self.gate is not None:
            self.gate.wait()
        if self.delay_s > 0:
            time.sleep(self.delay_s)
        for model in self.extra:
            model(images, tasks, prompts)
        self.calls += 1
        return self.cerebrum(images, tasks, prompts)


def load_cerebrum_2b(directory: Path, image_size: tuple[int, int]):
    """The random-weight Qwen3-VL-2B-shaped Cerebrum of cache_speed.md, saved under ``directory``."""
    from benchmarks.cache_speed import RANDOM_CEREBRUMS, make_random_cerebrum
    from lerobot_saivla.cerebrum.model import FrozenCerebrum

    text, vision = RANDOM_CEREBRUMS[CEREBRUM_2B]
    model_dir, params = make_random_cerebrum(directory, text, vision)
    cerebrum = FrozenCerebrum(str(model_dir), image_size=image_size, local_files_only=True)
    return cerebrum, params


def _relative(path) -> str:
    return os.path.relpath(path, REPO) if Path(path).resolve().is_relative_to(REPO) else str(path)


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q))


class ACTTimer:
    """LeRobot ACT (defaults, random weights) over the saivla checkpoint's camera and state features, fed the same
    preprocessed observations; returns a (D,) action per call like `PolicyDriver.act`."""

    def __init__(self, saivla_driver) -> None:
        from lerobot.policies.act.configuration_act import ACTConfig
        from lerobot.policies.act.modeling_act import ACTPolicy

        saivla = saivla_driver.policy.config
        torch.manual_seed(0)
        self.policy = ACTPolicy(
            ACTConfig(
                input_features=dict(saivla.input_features),
                output_features=dict(saivla.output_features),
                device="cpu",
                pretrained_backbone_weights=None,
            )
        ).eval()
        self.driver = saivla_driver

    def reset(self) -> None:
        self.policy.reset()

    def act(self, env, observation: dict) -> np.ndarray:
        from lerobot_saivla.eval.runner import batch_of_one, policy_inputs

        preprocessor, _, env_pre, _ = self.driver.processors
        with torch.inference_mode():
            batch = policy_inputs(batch_of_one(observation), [env.task_description], {}, preprocessor, env_pre)
            return self.policy.select_action(batch)[0].numpy()


class PacedTimer:
    """Acts at ``fps`` (waits for the next tick, never catching up after a late step) and times each policy call;
    with ``send=False`` the robot holds still (the measured state is sent) while the policy is timed."""

    def __init__(self, policy, fps: int, send: bool) -> None:
        self.policy, self.period, self.send = policy, 1.0 / fps, send
        self.latencies: list[float] = []
        self.first: list[bool] = []  # the scene's first step (its first context is waited for in both schedules)
        self.ages: list[int] = []
        self.next_tick = time.perf_counter()

    def reset(self, env) -> None:
        self.ages.extend(_ages(self.policy))
        self.policy.reset()
        self.next_tick = time.perf_counter()

    def act(self, env, observation: dict, step: int) -> np.ndarray:
        time.sleep(max(0.0, self.next_tick - time.perf_counter()))
        start = time.perf_counter()
        action = self.policy.act(env, observation)
        self.latencies.append(time.perf_counter() - start)
        self.first.append(step == 0)
        self.next_tick = max(start + self.period, time.perf_counter())
        return action if self.send else observation["agent_pos"].astype(np.float32)


def run_paced(policy, env, episodes: int, fps: int, episode_length: int, send: bool, label: str) -> dict:
    """``episodes`` scenes (seeds 0, 1, ...) of at most ``episode_length`` steps at ``fps``, through the shared
    episode loop: latency of every policy call, deadline misses, the context ages."""
    from lerobot_saivla.rollout import run_episode

    timer = PacedTimer(policy, fps, send)
    calls_before = _cerebrum_calls(policy)
    for seed in tqdm(range(episodes), desc=label, leave=False):
        run_episode(env, timer.act, seed, max_steps=episode_length, reset=timer.reset)
    timer.ages.extend(_ages(policy))
    ms = [1000 * value for value, first in zip(timer.latencies, timer.first, strict=True) if not first]
    first_ms = [1000 * value for value, first in zip(timer.latencies, timer.first, strict=True) if first]
    return {
        "steps": len(timer.latencies),
        "p50_ms": percentile(ms, 50),
        "p99_ms": percentile(ms, 99),
        "worst_ms": max(ms),
        "mean_ms": statistics.fmean(ms),
        "first_step_ms": statistics.fmean(first_ms),
        "deadline_misses": sum(value > timer.period for value in timer.latencies),
        "cerebrum_calls": _cerebrum_calls(policy) - calls_before,
        "context_age_mean_steps": statistics.fmean(timer.ages) if timer.ages else None,
        "context_age_max_steps": max(timer.ages) if timer.ages else None,
    }


def success_with_latency(args: argparse.Namespace, latency_steps: int) -> list[dict]:
    """Success of ``args.success_checkpoint`` on ``args.success_tasks`` (seeds 0 … episodes-1, the evaluation's first
    run), synchronous vs asynchronous with a Cerebrum ``latency_steps`` control steps late (simulated time)."""
    from lerobot_saivla.envs.bimanual_env import SaiVLABimanualEnv
    from lerobot_saivla.envs.tasks import TASKS
    from lerobot_saivla.eval.runner import EvalConfig, PolicyDriver, checkpoint_action_mode, needs_environment_state
    from lerobot_saivla.rollout import run_episode
    from lerobot_saivla.schedule import ContextSchedule, InlineExecutor

    checkpoint = str(args.success_checkpoint)
    action_mode = checkpoint_action_mode(EvalConfig(policy_path=checkpoint, output_dir=Path("unused")))
    rows = []
    for asynchronous in (False, True):
        for task in args.success_tasks:
            suite, _, ids = task.partition(":")
            driver = PolicyDriver(checkpoint, suite, image_size=tuple(args.image_size),
                                  policy_overrides={"async_cerebrum": asynchronous})  # fmt: skip
            policy = driver.policy
            if asynchronous:
                period = policy.context_schedule.period
                policy.context_schedule = ContextSchedule(period, True, InlineExecutor(), latency_steps=latency_steps)
            for task_id in [int(i) for i in ids.split(",")]:
                env = SaiVLABimanualEnv(suite, task_id, *args.image_size, action_mode=action_mode,
                                        environment_state=needs_environment_state(policy.config))  # fmt: skip
                ages, successes = [], []
                label = f"success {suite}/{task_id} {'async' if asynchronous else 'sync'}"

                def act(env, observation, step, driver=driver):
                    return driver.act(env, observation)

                for seed in tqdm(range(args.success_episodes), desc=label, leave=False):
                    episode = run_episode(env, act, seed, max_steps=TASKS[suite][task_id].max_steps,
                                          reset=lambda env, driver=driver: driver.reset())  # fmt: skip
                    successes.append(bool(episode.info.get("is_success", False)))
                    ages += [use.age for use in policy.context_schedule.uses]
                env.close()
                rows.append({"task": f"{suite}/{task_id}", "async": asynchronous, "episodes": len(successes),
                             "success": sum(successes) / len(successes), "context_age_max_steps": max(ages),
                             "context_age_mean_steps": statistics.fmean(ages)})  # fmt: skip
                print(rows[-1])
    return rows


def success_report(args: argparse.Namespace, call_s: float) -> dict:
    """The success table's section of the report: the asynchronous context ⌈call_s · fps⌉ control steps late."""
    latency_steps = math.ceil(call_s * args.fps)
    return {"command": command_line(), "checkpoint": _relative(args.success_checkpoint),
            "latency_steps": latency_steps, "rows": success_with_latency(args, latency_steps)}  # fmt: skip


def rerun_success(args: argparse.Namespace) -> dict:
    """The report in ``args.output_dir`` with its success section measured again (``--success-only``)."""
    path = args.output_dir / "async_cerebrum.json"
    if not path.is_file():
        raise SystemExit(f"--success-only needs the timing report {path} (the Cerebrum's measured call time); "
                         "run the full benchmark first.")  # fmt: skip
    if args.success_checkpoint is None:
        raise SystemExit("--success-only needs --success-checkpoint (the checkpoint whose success is measured).")
    torch.set_num_threads(args.threads)
    report = json.loads(path.read_text())
    if report.get("fps") != args.fps:
        raise SystemExit(f"The report in {path} was measured at {report.get('fps')} Hz, not --fps {args.fps}: "
                         "pass its rate or rerun the full benchmark.")  # fmt: skip
    report["success"] = success_report(args, report["cerebrum_2b"]["call_s"])
    return report


def _cerebrum_calls(policy) -> int:
    return getattr(getattr(policy, "policy", None), "cerebrum_calls", 0)


def _ages(policy) -> list[int]:
    schedule = getattr(getattr(policy, "policy", None), "context_schedule", None)
    return [] if schedule is None or not hasattr(schedule, "uses") else [use.age for use in schedule.uses]


def run(args: argparse.Namespace) -> dict:
    from lerobot_saivla.envs.bimanual_env import SaiVLABimanualEnv
    from lerobot_saivla.eval.runner import EvalConfig, PolicyDriver, checkpoint_action_mode, needs_environment_state

    torch.set_num_threads(args.threads)
    checkpoint = str(args.checkpoint)
    action_mode = checkpoint_action_mode(EvalConfig(policy_path=checkpoint, output_dir=Path("unused")))
    image_size = tuple(args.image_size)

    def driver(asynchronous: bool) -> PolicyDriver:
        return PolicyDriver(checkpoint, args.suite, image_size=image_size,
                            policy_overrides={"async_cerebrum": asynchronous})  # fmt: skip

    probe = driver(False)
    env = SaiVLABimanualEnv(args.suite, 0, *image_size, action_mode=action_mode,
                            environment_state=needs_environment_state(probe.policy.config))  # fmt: skip
    config = probe.policy.config
    report = {
        "command": command_line(),
        "machine": f"{platform.platform()}, {os.cpu_count()} CPUs, torch {torch.__version__}, {args.threads} threads",
        "checkpoint": _relative(checkpoint),
        "fps": args.fps,
        "episodes": args.episodes,
        "episode_length": args.episode_length,
        "cerebrum_period_steps": config.cerebrum_interval * config.n_action_steps,
        "chunk_size": config.chunk_size,
        "n_action_steps": config.n_action_steps,
        "rows": [],
    }

    work = Path(tempfile.mkdtemp(prefix="async_cerebrum_"))
    try:
        big, params = load_cerebrum_2b(work / "cerebrum_2b", tuple(config.cerebrum_image_size))
        observation, _ = env.reset(seed=0)
        views = torch.from_numpy(observation["pixels"]["main"]).permute(2, 0, 1)[None, None]  # (1, 1, 3, H, W)
        with torch.inference_mode():
            big(views, [env.task_description])  # warm-up
            times = []
            for _ in range(args.repeats):
                start = time.perf_counter()
                big(views, [env.task_description])
                times.append(time.perf_counter() - start)
        delay = statistics.median(times)
        report["cerebrum_2b"] = {"name": CEREBRUM_2B, "params": params, "call_s": delay, "calls_s": times}

        settings = [("injected", {"delay_s": delay})]
        if not args.skip_on_cpu:
            settings.append(("on the CPU", {"extra": big}))
        for setting, wrapper in settings:
            for asynchronous in (False, True):
                saivla = driver(asynchronous)
                saivla.policy.set_cerebrum(DelayedCerebrum(saivla.policy.cerebrum, **wrapper))
                label = f"saivla {'async' if asynchronous else 'sync'}, 2B {setting}"
                row = run_paced(saivla, env, args.episodes, args.fps, args.episode_length, send=True, label=label)
                saivla.policy.context_schedule.wait()  # no background call outlives its row
                report["rows"].append({"policy": label, "setting": setting, "async": asynchronous, **row})
                print(report["rows"][-1])
        act = ACTTimer(probe)
        row = run_paced(act, env, args.episodes, args.fps, args.episode_length, send=False, label="ACT")
        report["rows"].append({"policy": "ACT (LeRobot defaults)", "setting": "-", "async": None, **row,
                               "params": sum(p.numel() for p in act.policy.parameters())})  # fmt: skip
        report["act_chunk"] = {"chunk_size": act.policy.config.chunk_size,
                               "n_action_steps": act.policy.config.n_action_steps}  # fmt: skip
    finally:
        env.close()
        shutil.rmtree(work, ignore_errors=True)
    if args.success_checkpoint is not None:
        report["success"] = success_report(args, report["cerebrum_2b"]["call_s"])
    by = {(row["setting"], row["async"]): row for row in report["rows"]}
    act_row = report["rows"][-1]
    for setting, _ in settings:
        sync, asyn = by[(setting, False)], by[(setting, True)]
        report.setdefault("ratios", {})[setting] = {
            "worst_sync_over_async": sync["worst_ms"] / asyn["worst_ms"],
            "p99_sync_over_async": sync["p99_ms"] / asyn["p99_ms"],
            "worst_async_over_act": asyn["worst_ms"] / act_row["worst_ms"],
        }
    return report


def to_markdown(report: dict) -> str:
    big = report["cerebrum_2b"]
    lines = [
        "# Per-control-step latency: synchronous vs asynchronous Cerebrum, next to ACT",
        "",
        f"Command: `{report['command']}`  ",
        f"Machine: {report['machine']}; checkpoint `{report['checkpoint']}`; {report['episodes']} scenes per row at "
        f"{report['fps']} Hz (deadline {1000 / report['fps']:.0f} ms), ≤ {report['episode_length']} steps each; "
        f"K = {report['chunk_size']}, {report['n_action_steps']} steps executed per chunk, Cerebrum every "
        f"{report['cerebrum_period_steps']} steps.  ",
        f"Cerebrum cost: {big['name']}, {big['params'] / 1e9:.2f} B parameters, one call (batch 1, one view) "
        f"{big['call_s']:.2f} s on this CPU (median of {len(big['calls_s'])}).",
        "",
        "| policy | steps | p50 ms | p99 ms | worst ms | mean ms | scene's first step ms | deadline misses | "
        "Cerebrum calls | context age mean / max (steps) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for row in report["rows"]:
        age = (
            "-"
            if row["context_age_mean_steps"] is None
            else f"{row['context_age_mean_steps']:.0f} / {row['context_age_max_steps']}"
        )
        lines.append(
            f"| {row['policy']} | {row['steps']} | {row['p50_ms']:.1f} | {row['p99_ms']:.1f} | "
            f"{row['worst_ms']:.0f} | {row['mean_ms']:.1f} | {row['first_step_ms']:.0f} | {row['deadline_misses']} | "
            f"{row['cerebrum_calls']} | {age} |"
        )
    lines.append("")
    for setting, ratio in report["ratios"].items():
        lines.append(
            f"2B {setting}: worst step sync / async = {ratio['worst_sync_over_async']:.1f}×, p99 sync / async = "
            f"{ratio['p99_sync_over_async']:.1f}×, worst step async / ACT = {ratio['worst_async_over_act']:.1f}×."
        )
    if "success" in report:
        success = report["success"]
        lines += [
            "",
            *([f"Success table's command: `{success['command']}`", ""] if success.get("command") else []),
            f"Success of `{success['checkpoint']}` with that Cerebrum, in simulated time (the asynchronous context "
            f"arrives {success['latency_steps']} control steps after it is requested; the synchronous schedule makes "
            "the sim wait):",
            "",
            "| task | schedule | episodes | success % | context age mean / max (steps) |",
            "| --- | --- | --- | --- | --- |",
        ]
        for row in success["rows"]:
            schedule = "async" if row["async"] else "sync"
            lines.append(
                f"| {row['task']} | {schedule} | {row['episodes']} | {100 * row['success']:.0f} | "
                f"{row['context_age_mean_steps']:.0f} / {row['context_age_max_steps']} |"
            )
    act = report["act_chunk"]
    lines += [
        "",
        "p50 / p99 / worst / mean: every step but each scene's first, whose context both schedules wait for (it is "
        "listed apart; a deployment can compute it before the robot moves). Deadline misses count every step. "
        "Synchronous: the step at which a context is due waits for the Cerebrum (1 step in "
        f"{report['cerebrum_period_steps']}, so p99 sits at that boundary and the worst step is the Cerebrum's call). "
        "Asynchronous: that step starts the call in a background thread and decodes with the last context; the "
        "context age is the control steps since the observation it was computed from. With the 2B-shaped model on "
        "the same two cores, the background call competes with the Cerebellum for them. ACT decodes a chunk of "
        f"{act['chunk_size']} every {act['n_action_steps']} steps and pops its queue in between.",
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--output-dir", type=Path, default=BENCHMARK_RESULTS)
    parser.add_argument("--checkpoint", type=Path, default=DEFAULT_CHECKPOINT)
    parser.add_argument("--suite", default="put_in_pot")
    parser.add_argument("--image-size", type=int, nargs=2, default=(64, 64), metavar=("H", "W"))
    parser.add_argument("--episodes", type=int, default=4, help="Scenes per row (seeds 0, 1, ...).")
    parser.add_argument("--episode-length", type=int, default=400, help="At most this many steps per scene.")
    parser.add_argument("--fps", type=int, default=20, help="Control rate (the sim's: 20 Hz).")
    parser.add_argument("--repeats", type=int, default=3, help="Timed calls of the 2B-shaped Cerebrum.")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--skip-on-cpu", action="store_true", help="Only the injected-delay rows.")
    parser.add_argument("--success-checkpoint", type=Path, default=SUCCESS_CHECKPOINT,
                        help="Checkpoint whose success is measured with the latency (none: skip).")  # fmt: skip
    parser.add_argument("--success-tasks", nargs="+", default=["put_in_pot:0,1,2"])
    parser.add_argument("--success-episodes", type=int, default=10, help="Episodes per task and schedule.")
    parser.add_argument("--success-only", action="store_true",
                        help="Only the success table, with the call time of the report in --output-dir.")  # fmt: skip
    args = parser.parse_args(argv)
    report = rerun_success(args) if args.success_only else run(args)
    write_report(args.output_dir, "async_cerebrum", report, to_markdown(report))


if __name__ == "__main__":
    main()
