"""`saivla demo`: the whole system on this machine, offline, in one command (paper §Method, §Evaluation).

Stages, each resumable (a rerun skips finished stages and continues an interrupted one):

1. **data**: expert demonstrations from the bimanual sim (`saivla generate`) as a LeRobotDataset v3;
2. **cache**: Stage A, the frozen embedded Cerebrum's features at its cadence (`saivla cache build`);
3. **train**: Stage B, the fast CPU preset (end-effector actions, 64² views: the shipped checkpoint's setting)
   trained on the cache with the real `lerobot-train` (`--resume` after a kill);
4. **eval**: the compute-aware evaluation (`saivla eval`) with a Rerun recording of one episode;
5. **pretrained**: the shipped checkpoint (``pretrained/saivla-bimanual-sim``, trained on this machine; it runs from
   pixels, reading the object's pose from the main view) on a few fixed evaluation seeds no training episode used:
   its success count, and an image strip and a Rerun recording of its first successful episode (or the statement
   that none succeeded);
6. **report**: ``report.md`` + ``report.json`` + PNG plots (training loss, success, jitter, latency).

Profiles: the default fits ≤ 15 min on a 2-core CPU and is what CI runs; ``--quick`` (tiny policy, 32² views, a few
steps) runs in about a minute and is what the test suite runs. The embedded Cerebrum has random weights, so the demo
shows that the pipeline works and learns from data, not language grounding; trained results are in the README.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path

from lerobot_saivla.cache.build import build_cache
from lerobot_saivla.configuration_saivla import load_policy_preset, preset_path
from lerobot_saivla.eval.runner import EvalConfig, evaluate, format_mean_std, write_reports
from lerobot_saivla.recording.generate import GeneratorConfig, generate_dataset, parse_task_list
from lerobot_saivla.utils.checkpoints import last_complete_checkpoint
from lerobot_saivla.utils.io import atomic_savefig, atomic_write, atomic_write_json

STATE_FILE = "demo_state.json"
REPORT_JSON = "report.json"
REPORT_MD = "report.md"
LOSS_PNG = "train_loss.png"
RERUN_FILE = "episode.rrd"
STAGES = ("data", "cache", "train", "eval", "pretrained", "report")
SHIPPED_CHECKPOINT = Path(__file__).resolve().parents[1] / "pretrained" / "saivla-bimanual-sim"
"""Where a source checkout keeps the shipped checkpoint (Hub layout, as `saivla publish --stage-dir` stages it)."""
SHIPPED_REPO_ID = "lerobot-saivla/saivla-bimanual-sim"


def shipped_checkpoint() -> str | None:
    """The shipped checkpoint's folder when this is a source checkout that has it, else None."""
    return str(SHIPPED_CHECKPOINT) if (SHIPPED_CHECKPOINT / "config.json").is_file() else None


QUICK_POLICY = {
    "cerebrum_image_size": [64, 64],
    "image_size": [32, 32],
    "roi_size": [32, 32],
    "dim_model": 64,
    "n_heads": 2,
    "n_layers": 1,
    "dim_feedforward": 128,
    "vision_dim": 32,
    "vision_layers": 1,
    "vision_heads": 2,
    "pons_num_context_tokens": 8,
    "chunk_size": 10,
    "n_action_steps": 10,
    "scheduler_warmup_steps": 2,
    "scheduler_decay_steps": 20,
    "temperature_anneal_steps": 20,
}
"""Quick profile: the CPU preset shrunk to a tiny policy (same architecture) so the whole run takes minutes."""


@dataclass
class DemoConfig:
    output_dir: Path = Path("outputs/demo")
    quick: bool = False
    tasks: list[str] = field(default_factory=lambda: ["put_in_pot:0", "move_by_distance:0"])
    episodes_per_task: int = 20
    image_size: tuple[int, int] = (64, 64)  # main view of the recorded data and of the evaluation
    preset: str = "saivla_cpu_fast"  # the preset the shipped checkpoint was trained with (docs/training.md)
    action_mode: str = "end_effector"  # of the recorded data, hence of the trained policy (`saivla generate`)
    policy_overrides: dict = field(default_factory=dict)
    steps: int = 300
    batch_size: int = 16
    log_freq: int = 25
    num_workers: int = 2
    eval_runs: int = 2
    eval_episodes: int = 3
    eval_batch_size: int = 3
    episode_length: int | None = None  # evaluation horizon override (steps)
    seed: int = 1000
    pretrained: str | None = field(default_factory=shipped_checkpoint)  # folder or Hub id; None: stage skipped
    pretrained_tasks: list[str] = field(default_factory=lambda: ["put_in_pot:0,1,2", "move_by_distance:0,1,2"])
    pretrained_episodes: int = 3  # per task, seeds 0 … n-1 (run 0 of `saivla eval`'s evaluation seeds)
    pretrained_batch_size: int = 3

    @classmethod
    def quick_profile(cls, output_dir: Path = Path("outputs/demo_quick")) -> DemoConfig:
        return cls(
            output_dir=output_dir,
            quick=True,
            tasks=["put_in_pot:0"],
            episodes_per_task=2,
            image_size=(32, 32),
            policy_overrides=dict(QUICK_POLICY),
            steps=20,
            batch_size=4,
            log_freq=5,
            num_workers=0,
            eval_runs=1,
            eval_episodes=2,
            eval_batch_size=2,
            episode_length=40,
            pretrained_tasks=["put_in_pot:0"],
            pretrained_episodes=1,
            pretrained_batch_size=1,
        )

    def __post_init__(self) -> None:
        self.output_dir = Path(self.output_dir)
        self.image_size = tuple(self.image_size)
        if self.steps < 1 or self.batch_size < 1 or self.episodes_per_task < 1:
            raise ValueError(f"steps, batch_size and episodes_per_task must be ≥ 1; got {self.steps}, "
                             f"{self.batch_size}, {self.episodes_per_task}.")  # fmt: skip
        if self.pretrained_episodes < 1 or self.pretrained_batch_size < 1:
            raise ValueError(f"pretrained_episodes and pretrained_batch_size must be ≥ 1; got "
                             f"{self.pretrained_episodes}, {self.pretrained_batch_size}.")  # fmt: skip
        if self.steps % self.log_freq:
            raise ValueError(f"steps ({self.steps}) must be a multiple of log_freq ({self.log_freq}).")

    @property
    def dataset_root(self) -> Path:
        return self.output_dir / "dataset"

    @property
    def cache_dir(self) -> Path:
        return self.output_dir / "cache"

    @property
    def train_dir(self) -> Path:
        return self.output_dir / "train"

    @property
    def eval_dir(self) -> Path:
        return self.output_dir / "eval"

    @property
    def pretrained_dir(self) -> Path:
        return self.output_dir / "pretrained"

    @property
    def checkpoint(self) -> Path:
        return self.train_dir / "checkpoints" / "last" / "pretrained_model"


# State.


def _load_state(config: DemoConfig) -> dict:
    path = config.output_dir / STATE_FILE
    if not path.is_file():
        return {"config": _jsonable_config(config), "stages": {}}
    state = json.loads(path.read_text())
    if state.get("config") != _jsonable_config(config):
        raise ValueError(
            f"{config.output_dir} holds a demo run with other settings ({path}); resume it with the same options "
            "or pass another --output-dir (or --fresh to start over there)."
        )
    return state


def _save_state(config: DemoConfig, state: dict) -> None:
    atomic_write_json(config.output_dir / STATE_FILE, state)


def _jsonable_config(config: DemoConfig) -> dict:
    return json.loads(json.dumps(asdict(config), default=str))


def _stage(config: DemoConfig, state: dict, name: str, run) -> dict:
    """Run a stage unless the state says it finished; record its result and wall time."""
    done = state["stages"].get(name)
    if done is not None:
        print(f"[{name}] done earlier ({done['wall_s']:.0f} s), skipped")
        return done
    print(f"[{name}] {_STAGE_TITLES[name]}")
    start = time.perf_counter()
    result = run(config)
    result["wall_s"] = time.perf_counter() - start
    state["stages"][name] = result
    _save_state(config, state)
    print(f"[{name}] finished in {result['wall_s']:.0f} s")
    return result


_STAGE_TITLES = {
    "data": "expert demonstrations in the bimanual sim → LeRobotDataset v3",
    "cache": "Stage A: frozen Cerebrum features at its cadence → feature cache",
    "train": "Stage B: lerobot-train on the cache",
    "eval": "compute-aware evaluation in the sim (+ a Rerun recording)",
    "pretrained": "the shipped pretrained checkpoint on fixed unseen seeds (+ its first success)",
    "report": "report: Markdown, JSON and plots",
}


# Stages.


def _policy_config(config: DemoConfig):
    return load_policy_preset(preset_path(config.preset), config.policy_overrides)


def _run_data(config: DemoConfig) -> dict:
    tasks, per_suite = parse_task_list(config.tasks)
    generator = GeneratorConfig(
        root=config.dataset_root,
        repo_id="local/saivla_demo",
        tasks=tasks,
        episodes_per_task=config.episodes_per_task,
        episodes_per_suite=per_suite,
        image_size=config.image_size,
        action_mode=config.action_mode,
        resume=config.dataset_root.exists(),
    )
    meta = generate_dataset(generator, command="saivla demo")
    frames = sum(episode["length"] for episode in meta["episodes"])
    counts = Counter(f"{episode['suite']}/{episode['task_id']}" for episode in meta["episodes"])
    return {
        "root": str(config.dataset_root),
        "episodes": len(meta["episodes"]),
        "frames": frames,
        "tasks": dict(counts),
        "expert_failures": meta["generator"]["failures"],
        "splits": {name: len(indices) for name, indices in meta["splits"].items()},
    }


def _run_cache(config: DemoConfig) -> dict:
    manifest = build_cache(_policy_config(config), config.dataset_root, config.cache_dir, repo_id="local/saivla_demo")
    if not manifest["complete"]:
        raise RuntimeError(f"The Stage-A cache in {config.cache_dir} is incomplete; rerun `saivla demo` to resume.")
    calls = sum(len(episode["call_frames"]) for episode in manifest["episodes"].values())
    return {"dir": str(config.cache_dir), "version_hash": manifest["version_hash"], "calls": calls,
            "cerebrum": manifest["big_brain_id"], "layers": manifest["layers"], "d": manifest["d"]}  # fmt: skip


def policy_override_flags(overrides: dict) -> list[str]:
    """``{name: value}`` policy fields as `lerobot-train` flags (``--policy.<name>=<value>``, lists as JSON)."""
    return [f"--policy.{key}={json.dumps(value) if isinstance(value, list) else value}".replace(" ", "")
            for key, value in overrides.items()]  # fmt: skip


def train_command(config: DemoConfig, resume: bool = True) -> list[str]:
    """The `lerobot-train` command of the train stage; with ``resume``, after a kill, the one that continues from
    the last checkpoint."""
    bin_dir = Path(sys.executable).parent
    checkpoint = last_complete_checkpoint(config.train_dir) if resume else None
    if checkpoint is not None:
        return [str(bin_dir / "lerobot-train"),
                f"--config_path={checkpoint / 'pretrained_model' / 'train_config.json'}", "--resume=true"]  # fmt: skip
    return [
        str(bin_dir / "lerobot-train"),
        f"--config_path={preset_path(config.preset)}",
        "--dataset.repo_id=local/saivla_demo",
        f"--dataset.root={config.dataset_root}",
        f"--policy.cerebrum_cache={config.cache_dir}",
        "--policy.device=cpu",
        f"--output_dir={config.train_dir}",
        "--job_name=saivla_demo",
        f"--steps={config.steps}",
        f"--batch_size={config.batch_size}",
        f"--num_workers={config.num_workers}",
        f"--log_freq={config.log_freq}",
        f"--save_freq={max(config.log_freq, config.steps // 4 // config.log_freq * config.log_freq)}",
        f"--seed={config.seed}",
        "--wandb.enable=false",
        *policy_override_flags(config.policy_overrides),
    ]


LOSS_PATTERN = re.compile(r"\bloss:([-+0-9.eE]+)")
STEP_PATTERN = re.compile(r"\bstep:(\S+)")


def _run_train(config: DemoConfig) -> dict:
    import os

    command = train_command(config)
    log_path = config.output_dir / "train.log"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
    print("  " + " ".join(command))
    with open(log_path, "a") as log:
        process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        for line in process.stdout:
            log.write(line)
            step, loss = STEP_PATTERN.search(line), LOSS_PATTERN.search(line)
            if step and loss:
                print(f"  step {step.group(1)}/{config.steps}  loss {float(loss.group(1)):.3f}", flush=True)
        process.wait()
    if process.returncode != 0:
        tail = log_path.read_text()[-3000:]
        raise RuntimeError(f"lerobot-train failed (exit {process.returncode}); see {log_path}:\n{tail}")
    losses = read_losses(log_path, config.log_freq)
    fresh = ["lerobot-train", *train_command(config, resume=False)[1:]]
    return {"checkpoint": str(config.checkpoint), "steps": config.steps, "command": " ".join(fresh),
            "final_loss": losses[-1][1] if losses else None, "log": str(log_path)}  # fmt: skip


def read_losses(log_path: Path, log_freq: int) -> list[tuple[int, float]]:
    """(step, loss) of every lerobot-train log line (one every ``log_freq`` steps, resumed runs appended)."""
    losses = []
    for line in log_path.read_text().splitlines():
        match = LOSS_PATTERN.search(line)
        if match and STEP_PATTERN.search(line):
            losses.append(((len(losses) + 1) * log_freq, float(match.group(1))))
    return losses


def _run_eval(config: DemoConfig) -> dict:

    suites, _ = parse_task_list(config.tasks)
    eval_config = EvalConfig(
        policy_path=str(config.checkpoint),
        output_dir=config.eval_dir,
        suites=suites,
        runs=config.eval_runs,
        episodes=config.eval_episodes,
        batch_size=config.eval_batch_size,
        image_size=config.image_size,
        episode_length=config.episode_length,
        rerun_path=config.output_dir / RERUN_FILE,
    )
    results = evaluate(eval_config)
    write_reports(config.eval_dir, results)
    return {"dir": str(config.eval_dir), "results": str(config.eval_dir / "results.json"),
            "rerun": str(config.output_dir / RERUN_FILE)}  # fmt: skip


def _run_pretrained(config: DemoConfig) -> dict:
    """The shipped checkpoint through `saivla eval` (1 run × ``pretrained_episodes`` per task, at the view size it was
    trained at), keeping its first successful episode; the success count per task."""
    from lerobot.configs.policies import PreTrainedConfig

    from lerobot_saivla.eval.runner import EPISODES_FILE, read_episodes

    if config.pretrained is None:
        print("  no shipped checkpoint in this install (a source checkout has pretrained/saivla-bimanual-sim); skipped")
        return {"skipped": True}
    suites, _ = parse_task_list(config.pretrained_tasks)
    image_size = tuple(PreTrainedConfig.from_pretrained(config.pretrained).image_size)
    eval_config = EvalConfig(
        policy_path=config.pretrained,
        output_dir=config.pretrained_dir,
        suites=suites,
        runs=1,
        episodes=config.pretrained_episodes,
        batch_size=config.pretrained_batch_size,
        image_size=image_size,
        first_success_dir=config.pretrained_dir,
    )
    results = evaluate(eval_config)
    records = read_episodes(config.pretrained_dir / EPISODES_FILE)
    per_task = Counter(f"{r['suite']}/{r['task_id']}" for r in records)
    successes = Counter(f"{r['suite']}/{r['task_id']}" for r in records if r["success"])
    first = results["first_success"]
    print(f"  {sum(successes.values())} of {len(records)} episodes succeeded"
          + (f"; the first: {first['task']}, seed {first['seed']}" if first else ""))  # fmt: skip
    return {
        "checkpoint": config.pretrained,
        "dir": str(config.pretrained_dir),
        "results": str(config.pretrained_dir / "results.json"),
        "image_size": list(image_size),
        "seeds": [eval_config.episode_seed(0, e) for e in range(config.pretrained_episodes)],
        "episodes": len(records),
        "successes": sum(successes.values()),
        "tasks": {task: {"episodes": n, "successes": successes[task]} for task, n in per_task.items()},
        "first_success": first,
    }


def _pretrained_lines(config: DemoConfig, pretrained: dict) -> list[str]:
    """The report's section on the shipped checkpoint."""
    if pretrained.get("skipped"):
        return [
            "## The shipped pretrained checkpoint",
            "",
            "Not evaluated: this install has no `pretrained/saivla-bimanual-sim` (a source checkout has it).",
        ]
    seeds = ", ".join(map(str, pretrained["seeds"]))
    shipped = pretrained["checkpoint"] == shipped_checkpoint()
    name = (f"`{SHIPPED_REPO_ID}` (from pixels alone: it reads the object's pose from the main view, see its model "
            "card)") if shipped else f"`{pretrained['checkpoint']}`"  # fmt: skip
    lines = [
        "## The shipped pretrained checkpoint" if shipped else "## The pretrained checkpoint",
        "",
        f"{name} on evaluation seeds "
        f"{seeds} of each task (no training episode used them), {pretrained['image_size'][0]}² main view: "
        f"**{pretrained['successes']} of {pretrained['episodes']} episodes succeeded**.",
        "",
        "| task | successes |",
        "| --- | --- |",
        *(f"| {task} | {row['successes']} / {row['episodes']} |" for task, row in pretrained["tasks"].items()),
        "",
    ]
    first = pretrained["first_success"]
    if first is None:
        lines.append("None of these episodes succeeded, so there is no success to show.")
    else:
        strip = Path(first["strip"]).relative_to(config.output_dir)
        rerun = Path(first["rerun"]).relative_to(config.output_dir)
        lines += [f"The first success, {first['task']} seed {first['seed']} ({first['steps']} control steps); the "
                  f"whole episode in Rerun: `rerun {rerun}`.", "", f"![first success]({strip})"]  # fmt: skip
    return [*lines, "", "Full evaluation: [pretrained/results.md](pretrained/results.md)."]


def _run_report(config: DemoConfig, state: dict, command: str) -> dict:

    stages = state["stages"]
    results = json.loads(Path(stages["eval"]["results"]).read_text())
    losses = read_losses(Path(stages["train"]["log"]), config.log_freq)
    plot_losses(losses, config.output_dir / LOSS_PNG)
    tasks = {
        name: {
            "success": task["summary"]["success"],
            "position_error_median": task["summary"]["position_error_median"],
            "jitter": task["summary"]["jitter"],
            "jerk": task["summary"]["jerk"],
            "sr_cn": task["summary"]["sr_cn"],
        }
        for name, task in results["tasks"].items()
    }
    artifacts = {
        "dataset": stages["data"]["root"],
        "cache": stages["cache"]["dir"],
        "checkpoint": stages["train"]["checkpoint"],
        "evaluation": stages["eval"]["results"],
        "train_loss_png": str(config.output_dir / LOSS_PNG),
        "eval_pngs": [str(config.eval_dir / name) for name in ("success.png", "jitter_hist.png", "latency.png")],
        "rerun": stages["eval"]["rerun"],
        "pretrained": stages["pretrained"].get("results"),
        "first_success": (stages["pretrained"].get("first_success") or {}).get("strip"),
    }
    report = {
        "command": command,
        "profile": "quick" if config.quick else "default",
        "config": state["config"],
        "stages": {name: stages[name] for name in STAGES if name in stages},
        "train_loss": losses,
        "tasks": tasks,
        "compute": results["compute"],
        "artifacts": artifacts,
    }
    atomic_write_json(config.output_dir / REPORT_JSON, report)
    lines = [
        f"# saivla demo ({report['profile']} profile)",
        "",
        "Data → Stage-A cache → Stage-B training (lerobot-train) → compute-aware evaluation, on this machine, offline. "
        "The embedded Cerebrum has **random weights** (no language grounding): these numbers show the pipeline "
        "works and how much compute each part takes, not the trained results (README).",
        "",
        f"Command: `{command}`",
        "",
        "| stage | wall time | result |",
        "| --- | --- | --- |",
        f"| data | {stages['data']['wall_s']:.0f} s | {stages['data']['episodes']} expert episodes, "
        f"{stages['data']['frames']} frames ({', '.join(f'{k}: {v}' for k, v in stages['data']['tasks'].items())}) |",
        f"| cache | {stages['cache']['wall_s']:.0f} s | {stages['cache']['calls']} Cerebrum calls cached, "
        f"version hash `{stages['cache']['version_hash'][:12]}` |",
        f"| train | {stages['train']['wall_s']:.0f} s | {stages['train']['steps']} steps, final loss "
        f"{stages['train']['final_loss']:.3f} |",
        f"| eval | {stages['eval']['wall_s']:.0f} s | {config.eval_runs} runs × {config.eval_episodes} episodes "
        "per task |",
        "",
        "| task | success % | position error cm (median) | jitter | jerk rad/s³ | SR_cn per TFLOP/s |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for name, task in tasks.items():
        lines.append(
            f"| {name} | {format_mean_std(task['success'], 100, 1)} | "
            f"{format_mean_std(task['position_error_median'], 100, 2)} | {format_mean_std(task['jitter'], 1, 3)} | "
            f"{format_mean_std(task['jerk'], 1, 1)} | {format_mean_std(task['sr_cn'], 1, 3)} |"
        )
    lines += [
        "",
        f"Training command: `{stages['train']['command']}`",
        "",
        f"![training loss]({LOSS_PNG})  ![success](eval/success.png)  ![latency](eval/latency.png)",
        "",
        f"Full evaluation: [eval/results.md](eval/results.md). One episode in Rerun: `rerun {RERUN_FILE}`.",
        "",
        *_pretrained_lines(config, stages["pretrained"]),
    ]
    atomic_write(config.output_dir / REPORT_MD, lambda file: file.write("\n".join(lines) + "\n"))
    return {"report": str(config.output_dir / REPORT_MD), "json": str(config.output_dir / REPORT_JSON)}


def plot_losses(losses: list[tuple[int, float]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(6, 3.5))
    if losses:
        steps, values = zip(*losses, strict=True)
        axis.plot(steps, values, marker="o", markersize=3)
    axis.set_xlabel("optimizer step")
    axis.set_ylabel("ParaCAT loss")
    axis.set_title("Stage-B training loss (lerobot-train)")
    axis.grid(alpha=0.3)
    figure.tight_layout()
    atomic_savefig(figure, path, dpi=100)
    plt.close(figure)


def run_demo(config: DemoConfig, command: str = "saivla demo") -> dict:
    """Run (or continue) every stage; returns the report dict. ``command`` is printed in the report."""
    config.output_dir.mkdir(parents=True, exist_ok=True)
    state = _load_state(config)
    _save_state(config, state)
    runners = {"data": _run_data, "cache": _run_cache, "train": _run_train, "eval": _run_eval,
               "pretrained": _run_pretrained}  # fmt: skip
    for name, run in runners.items():
        _stage(config, state, name, run)
    state["stages"].pop("report", None)  # always rewritten from the finished stages
    _stage(config, state, "report", lambda c: _run_report(c, state, command))
    total = sum(stage["wall_s"] for stage in state["stages"].values())
    print(f"Demo finished ({total:.0f} s of stage time): {config.output_dir / REPORT_MD}")
    return json.loads((config.output_dir / REPORT_JSON).read_text())
