"""Question: at equal training compute on the same data, does `saivla` or LeRobot's ACT learn the tasks (targets:
≥ 80 % put_in_pot, ≥ 60 % move_by_distance, ≥ ACT)? The same driver answered the follow-ups: decoding, DART pushes,
retraining on a DAgger aggregate, the privileged object pose, a half-size Cerebellum, wrist ROIs on / off.

Result: neither succeeds (0 % in 300 episodes each at 180 CPU-minutes, `saivla_vs_act.md`); ACT's hands get ~2.5×
nearer the cube (15 / 12 cm vs 37 / 28 cm put_in_pot / move_by_distance at 180 CPU-minutes, `saivla_vs_act_curve.md`).
The follow-ups also reach 0 %: sigma-delta decoding gets closer than hysteresis at every point of a 74-minute curve
(`saivla_decoding_curve.md`), the object's pose brings `saivla` to 11.6 / 13.2 cm (move_by_distance / put_in_pot,
`privileged_state_curve.md`), a half-size Cerebellum buys 3.7× the samples but no progress
(`cheap_cerebellum_curve.md`, `small_pose_curve.md`), pushed data reaches 14.5 cm on move_by_distance vs 33 cm
(`saivla_dart_curve.md`), retraining on 750 episodes 17.4 / 31.1 cm (`saivla_retrain750.md`); ROIs on / off at 15
CPU-minutes: the object never moves (`roi_on_off.md`). All in experiments/results/.

    saivla generate --root $RUNS/standard_256 --repo-id local/saivla_standard --set standard --image-size 256 256
    python -m experiments.train_budget --dataset-root $RUNS/standard_256 --work-dir $RUNS/compare \
        --variants saivla act --budget-cpu-min 180 --save-freq 50 --name saivla_vs_act
    python -m experiments.train_budget --dataset-root $RUNS/standard_256 --work-dir $RUNS/roi \
        --variants saivla saivla_roi_off --seeds 1000 1001 1002 --tasks move_by_distance:0,1,2 --train-on-eval-tasks \
        --budget-cpu-min 15 --save-freq 50 --runs 2 --episodes 5 --name roi_on_off

(each report's exact command is in its file). Trained results under one compute budget: policy variants × training
seeds trained by the real `lerobot-train` on the same dataset, each stopped at the same CPU budget, all evaluated by
the same harness (`saivla eval`: R runs × E episodes per task at the 256² main view), and one side-by-side table.

Variants (`benchmarks.train_step.VARIANTS`, whose step cost that benchmark measures): ``saivla`` (CPU preset, Stage
B on its Stage-A cache, wrist ROIs on), ``saivla_roi_off`` (the same with ``--policy.use_roi=false``: ablation A2),
``saivla_soft_labels`` (``--policy.label_window=5``: the duty cycle of the ternary labels over 5 steps as the
cross-entropy's target) and ``act`` (LeRobot ACT, no pretrained backbone download).

Fairness: every training runs with one CPU thread (OMP_NUM_THREADS=1, no dataloader workers) and is stopped when its
process has used ``--budget-cpu-min`` minutes of CPU time (on an otherwise idle core that is the same wall clock;
CPU time stays fair when ``--parallel`` trainings or other jobs share the machine). Its last checkpoint (saved every
``--save-freq`` steps) is evaluated. The Stage-A cache is built once, its cost reported separately.

Resumable: ``<work-dir>/state.json`` holds each run's CPU seconds and status; a killed training continues from its last
checkpoint with the rest of its budget (SIGTERM stops each training right after its next checkpoint, so no CPU is
spent on unsaved steps; a run that reaches its budget does the same, up to ``--budget-grace-cpu-min`` past it, and
reports quote the evaluated checkpoint's own CPU time), and the evaluation keeps finished episodes.
``--saivla-eval-override`` sets inference settings of the saivla variants' evaluation (e.g. ``reanchor_tolerance=0``
for a checkpoint saved before that default), ``--saivla-train-override`` their first training launch's (e.g.
``scheduler_decay_steps`` sized to a larger budget). Raising ``--budget-cpu-min`` continues trained runs from their
last checkpoint.

Learning curve (stage ``curve``): the driver records the CPU time of every checkpoint and keeps the first one after
every ``--keep-every-cpu-min`` (deleting the others' files as it goes: ACT saves 0.6 GB per checkpoint); ``curve``
evaluates those cheaply and tabulates success, position error and progress (closest hand–object approach, object
moved / lifted) against training CPU-minutes, with a plot.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

from benchmarks.report import BIN, CPU_PRESET, EXPERIMENT_RESULTS, command_line, write_report
from benchmarks.train_step import NEEDS_CACHE, VARIANTS
from experiments.side_by_side import pooled, pooled_task_metrics
from lerobot_saivla.utils.checkpoints import last_complete_checkpoint
from lerobot_saivla.utils.io import atomic_savefig

os.environ.setdefault("MUJOCO_GL", "egl")
ONE_THREAD = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled",
              "SVT_LOG": "1"}  # fmt: skip
"""Per-run metrics of `saivla eval` the report's progress table pools (what a policy at 0 % success has learnt)."""


def _load_state(work_dir: Path) -> dict:
    path = work_dir / "state.json"
    return json.loads(path.read_text()) if path.is_file() else {"runs": {}, "cache": None}


def _save_state(work_dir: Path, state: dict) -> None:
    from lerobot_saivla.utils.io import atomic_write_json

    atomic_write_json(work_dir / "state.json", state)


def _runs(args) -> list[tuple[str, str, int]]:
    return [(f"{variant}_seed{seed}", variant, seed) for variant in args.variants for seed in args.seeds]


def build_cache(args, state: dict) -> None:
    if state["cache"] is not None or not NEEDS_CACHE & set(args.variants):
        return
    start = time.perf_counter()
    subprocess.run(
        [str(BIN / "saivla"), "cache", "build", "--dataset-root", str(args.dataset_root), "--repo-id", args.repo_id,
         "--output", str(args.work_dir / "cache"), "--config", str(CPU_PRESET)],
        check=True, env={**os.environ, **ONE_THREAD, "OMP_NUM_THREADS": "2"},
    )  # fmt: skip
    state["cache"] = {"wall_s": time.perf_counter() - start, "dir": str(args.work_dir / "cache")}
    _save_state(args.work_dir, state)


def training_episodes(args) -> list[int] | None:
    """With ``--train-on-eval-tasks``: the dataset's episodes whose instruction is one of the evaluated tasks'
    (so a suite-specific comparison spends its whole budget on that suite); else None (every episode)."""
    if not args.train_on_eval_tasks:
        return None
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    from lerobot_saivla.envs.tasks import get_task
    from lerobot_saivla.recording.generate import parse_task_list

    suites, _ = parse_task_list(args.tasks)
    instructions = {get_task(suite, task_id).instruction for suite, ids in suites.items() for task_id in ids}
    episodes = LeRobotDatasetMetadata(args.repo_id, root=args.dataset_root).episodes
    selected = [int(e["episode_index"]) for e in episodes if set(e["tasks"]) & instructions]
    if not selected:
        raise ValueError(f"No episode of {args.dataset_root} has one of the instructions {sorted(instructions)}.")
    return selected


def train_command(args, name: str, variant: str, seed: int) -> list[str]:
    output = args.work_dir / "train" / name
    checkpoint = last_complete_checkpoint(output)
    if checkpoint is not None:
        last = checkpoint / "pretrained_model" / "train_config.json"
        # A resumed run would keep its first launch's save_freq: a budget stop loses the steps since its last save.
        return [str(BIN / "lerobot-train"), f"--config_path={last}", "--resume=true", f"--save_freq={args.save_freq}"]
    command = [str(BIN / "lerobot-train"), *VARIANTS[variant](args), f"--dataset.repo_id={args.repo_id}",
            f"--dataset.root={args.dataset_root}", f"--output_dir={output}", f"--steps={args.max_steps}",
            f"--batch_size={args.batch_size}", "--num_workers=0", f"--save_freq={args.save_freq}", "--log_freq=50",
            f"--seed={seed}", "--wandb.enable=false", f"--job_name={name}"]  # fmt: skip
    if args.amp:  # every variant: the same precision for saivla and its peer
        command.append("--policy.use_amp=true")
    if variant in NEEDS_CACHE:  # policy settings of a first launch; a resumed run keeps its saved config
        command += [f"--policy.{field}={value}" for field, value in _pairs(args.saivla_train_override)]
    episodes = training_episodes(args)
    return command if episodes is None else [*command, f"--dataset.episodes={episodes}"]


def _pairs(overrides: list[str]) -> list[tuple[str, str]]:
    pairs = [item.split("=", 1) for item in overrides]
    bad = [item for item, pair in zip(overrides, pairs, strict=True) if len(pair) != 2 or not pair[0]]
    if bad:
        raise SystemExit(f"Overrides must be NAME=VALUE (e.g. scheduler_decay_steps=20000); got {bad}.")
    return [(name, value) for name, value in pairs]


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a running process (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _checkpoints(output: Path) -> dict[int, Path]:
    """Step → folder of the saved checkpoints (lerobot-train pads the step to the digits of ``--steps``)."""
    folder = output / "checkpoints"
    if not folder.is_dir():
        return {}
    return {int(p.name): p for p in folder.iterdir() if p.name.isdigit() and not p.is_symlink()}


def first_after_each_mark(checkpoints: list[tuple[int, float]], every_s: float) -> list[int]:
    """Steps of the first checkpoint at or after each multiple of ``every_s`` CPU seconds ((step, CPU s) in step
    order; none for ``every_s`` 0): the learning curve's checkpoints, kept by pruning."""
    steps, mark = [], 0.0
    for step, cpu in checkpoints if every_s > 0 else ():
        if cpu >= mark:
            steps.append(step)
            mark = (cpu // every_s + 1) * every_s
    return steps


def prune_checkpoints(output: Path, checkpoint_cpu_s: dict[str, float], keep_every_s: float) -> list[int]:
    """Free the disk a long run would fill (ACT: 0.6 GB per checkpoint): delete every checkpoint but the last one
    and, for the learning curve, the first one at or after each multiple of ``keep_every_s`` CPU seconds (of
    those only ``pretrained_model`` stays: the optimizer state is needed to resume, and only the last one resumes).
    Checkpoints without a recorded CPU time (saved before it was recorded) are left alone. Returns the deleted steps.
    """
    last = _last_step(output)
    if last is None:  # no complete checkpoint to resume from: delete nothing
        return []
    recorded = sorted((int(step), cpu) for step, cpu in checkpoint_cpu_s.items())
    keep = set(first_after_each_mark(recorded, keep_every_s))
    deleted, folders = [], _checkpoints(output)
    for step, _ in recorded:
        folder = folders.get(step)
        if step >= last or folder is None:
            continue
        if step in keep:
            shutil.rmtree(folder / "training_state", ignore_errors=True)
        else:
            shutil.rmtree(folder)
            deleted.append(step)
    return deleted


def _last_step(output: Path) -> int | None:
    """Step of the last complete checkpoint (`last_complete_checkpoint`)."""
    checkpoint = last_complete_checkpoint(output)
    return int(checkpoint.name) if checkpoint is not None else None


_STOP = {"requested": False}  # set by SIGTERM: every training stops right after its next checkpoint


def _request_stop(*_) -> None:
    _STOP["requested"] = True
    print("train_budget: SIGTERM — each training stops after its next checkpoint, then the driver exits (SIGINT: at "
          "once)", flush=True)  # fmt: skip


def _default_sigint() -> None:
    """Child preexec: a driver started with ``&`` ignores SIGINT, and its children would inherit that."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def needs_training(record: dict | None, budget_s: float, work_dir: Path) -> bool:
    """Whether a run has budget left. A run trained to a smaller budget continues from its last checkpoint when
    ``--budget-cpu-min`` is raised (its evaluation of the earlier checkpoint is kept as ``eval/<name>@<step>``);
    one that reached ``--max-steps`` is done."""
    if record is None or not record["trained"]:
        return True
    if record.get("reached_max_steps") or record["cpu_s"] >= budget_s:
        return False
    name = f"{record['variant']}_seed{record['seed']}"
    evaluated = work_dir / "eval" / name
    if evaluated.is_dir():
        evaluated.rename(evaluated.with_name(f"{name}@{record.get('checkpoint_step')}"))
    record["trained"] = False
    return True


def _checkpoint_cpu_min(record: dict) -> str:
    """The evaluated (last) checkpoint's training CPU-minutes, as recorded when it appeared ("?" if it was not)."""
    cpu = record.get("checkpoint_cpu_s", {}).get(str(record.get("checkpoint_step")))
    return "?" if cpu is None else f"{cpu / 60:.0f}"


def _record_checkpoint(args, name: str, record: dict) -> None:
    """Note the CPU time at which each checkpoint appeared (the learning curve's x axis) and prune older ones."""
    step = _last_step(args.work_dir / "train" / name)
    checkpoint_cpu_s = record.setdefault("checkpoint_cpu_s", {})
    if step is None or str(step) in checkpoint_cpu_s:
        return
    checkpoint_cpu_s[str(step)] = round(record["cpu_s"], 2)
    prune_checkpoints(args.work_dir / "train" / name, checkpoint_cpu_s, 60 * args.keep_every_cpu_min)


def budget_stop_now(args, cpu_s: float, budget_s: float, step_at_budget: int | None, step: int | None) -> bool:
    """Whether a run past its budget stops now. With ``--budget-grace-cpu-min`` G > 0 it runs on until its next
    checkpoint (the steps since its last save are kept, not thrown away) but no longer than G CPU-minutes past the
    budget; with G = 0 it stops at the budget. Reports quote the evaluated checkpoint's own CPU time either way."""
    saved_since = step is not None and step != step_at_budget
    return saved_since or cpu_s >= budget_s + 60 * args.budget_grace_cpu_min


def train(args, state: dict) -> None:
    """Every run to its CPU budget, ``--parallel`` at a time, one thread each. Resumable: SIGTERM stops each
    training right after its next checkpoint (no CPU spent on steps that are not saved), SIGINT stops them at
    once; either way each run's CPU time is kept and a rerun continues from its last checkpoint."""
    budget = 60 * args.budget_cpu_min
    signal.signal(signal.SIGTERM, _request_stop)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    queue = [run for run in _runs(args) if needs_training(state["runs"].get(run[0]), budget, args.work_dir)]
    running: dict[str, tuple[subprocess.Popen, float]] = {}
    stop_after: dict[str, int] = {}  # run -> its last checkpoint step when the stop was requested
    at_budget: dict[str, int | None] = {}  # run -> its last checkpoint step when it reached its budget
    try:
        while queue or running:
            while queue and len(running) < args.parallel and not _STOP["requested"]:
                name, variant, seed = queue.pop(0)
                record = state["runs"].setdefault(name, {"variant": variant, "seed": seed, "cpu_s": 0.0,
                                                         "wall_s": 0.0, "launches": 0, "trained": False})  # fmt: skip
                log = open(args.work_dir / f"train_{name}.log", "a")
                process = subprocess.Popen(train_command(args, name, variant, seed), stdout=log,
                                           stderr=subprocess.STDOUT, env={**os.environ, **ONE_THREAD},
                                           preexec_fn=_default_sigint)  # fmt: skip
                record["launches"] += 1
                running[name] = (process, record["cpu_s"], record["wall_s"], time.perf_counter())
            time.sleep(5)
            for name, (process, cpu_before, wall_before, started) in list(running.items()):
                record = state["runs"][name]
                finished = process.poll() is not None
                if not finished:
                    record["cpu_s"] = cpu_before + cpu_seconds(process.pid)
                record["wall_s"] = wall_before + time.perf_counter() - started
                _record_checkpoint(args, name, record)
                if _STOP["requested"] and not finished:
                    step = _last_step(args.work_dir / "train" / name) or 0
                    if step > stop_after.setdefault(name, step):
                        process.send_signal(signal.SIGINT)
                        process.wait(timeout=120)
                        del running[name]
                        print(
                            f"{name}: stopped after checkpoint {step}, {record['cpu_s'] / 60:.1f} CPU-min", flush=True
                        )
                        continue
                if finished and process.returncode != 0:
                    raise RuntimeError(f"{name}: lerobot-train exited with {process.returncode}; see "
                                       f"{args.work_dir}/train_{name}.log (rerun to resume)")  # fmt: skip
                step = _last_step(args.work_dir / "train" / name)
                if not finished and record["cpu_s"] >= budget:
                    at_budget.setdefault(name, step)
                if finished or (name in at_budget and budget_stop_now(args, record["cpu_s"], budget,
                                                                      at_budget[name], step)):  # fmt: skip
                    if not finished:
                        process.send_signal(signal.SIGINT)
                        process.wait(timeout=120)
                    record["trained"], record["reached_max_steps"] = True, finished
                    record["checkpoint_step"] = _last_step(args.work_dir / "train" / name)
                    del running[name]
                    print(f"{name}: {record['cpu_s'] / 60:.1f} CPU-min ({record['wall_s'] / 60:.1f} min wall), "
                          f"last checkpoint at step {record['checkpoint_step']}", flush=True)  # fmt: skip
            _save_state(args.work_dir, state)
            if _STOP["requested"] and not running:
                return
    finally:
        for process, *_ in running.values():
            process.send_signal(signal.SIGINT)
            process.wait(timeout=120)
        _save_state(args.work_dir, state)


def _eval_command(args, state: dict, name: str, checkpoint: Path, output: Path, runs: int, episodes: int) -> list:
    command = [str(BIN / "saivla"), "eval", "--policy-path", str(checkpoint), "--output-dir", str(output),
               "--tasks", *args.tasks, "--runs", str(runs), "--episodes", str(episodes),
               "--batch-size", str(args.eval_batch_size), "--image-size", *map(str, args.eval_image_size)]  # fmt: skip
    if args.episode_length:
        command += ["--episode-length", str(args.episode_length)]
    if args.saivla_eval_override and state["runs"][name]["variant"] in NEEDS_CACHE:
        command += ["--policy-override", *args.saivla_eval_override]
    return command


def _eval_root(args, kind: str) -> Path:
    """``work_dir/eval`` or ``work_dir/eval_curve``; with ``--eval-tag T`` ``eval@T`` / ``eval_curve@T``, so the same
    checkpoints can be evaluated again under other inference settings without mixing the results."""
    return args.work_dir / (f"{kind}@{args.eval_tag}" if args.eval_tag else kind)


def _label(args, variant: str) -> str:
    """A variant's name in the tables and plots: ``saivla``, or ``saivla@T`` with ``--eval-tag T``."""
    return f"{variant}@{args.eval_tag}" if args.eval_tag else variant


def run_all(args, jobs: list[tuple[str, list[str]]]) -> None:
    """Run (log name, command) jobs ``--parallel`` at a time, one thread each; raise on the first failure."""
    queue, running = list(jobs), []
    while queue or running:
        while queue and len(running) < args.parallel:
            log_name, command = queue.pop(0)
            log = open(args.work_dir / f"{log_name}.log", "a")
            running.append((log_name, subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT,
                                                       env={**os.environ, **ONE_THREAD})))  # fmt: skip
        time.sleep(5)
        for log_name, process in list(running):
            if process.poll() is not None:
                running.remove((log_name, process))
                if process.returncode != 0:
                    raise RuntimeError(f"{log_name} failed; see {args.work_dir}/{log_name}.log")


def _view(args) -> str:
    height, width = args.eval_image_size
    return f"{height}²" if height == width else f"{height}×{width}"


def evaluate(args, state: dict) -> None:
    """Every trained run's last checkpoint through `saivla eval` (resumable: finished episodes are kept)."""
    jobs = []
    for name, *_ in _runs(args):
        checkpoint = args.work_dir / "train" / name / "checkpoints" / "last" / "pretrained_model"
        output = _eval_root(args, "eval") / name
        command = _eval_command(args, state, name, checkpoint, output, args.runs, args.episodes)
        jobs.append((f"{output.parent.name}_{name}", command))  # log eval[@TAG]_<name>.log
    run_all(args, jobs)


def curve_points(output: Path, record: dict, every_s: float, steps: list[int] | None = None) -> list[dict]:
    """The learning curve's checkpoints of one run: the first one at or after every multiple of ``every_s`` CPU
    seconds, and the last one; or, with ``steps``, exactly those steps (equal-sample points of a screening). Their
    CPU time is the recorded one; for checkpoints saved before it was recorded it is estimated as step × (the run's
    CPU seconds / its last step) (``estimated``: true)."""
    recorded = {int(step): cpu for step, cpu in record.get("checkpoint_cpu_s", {}).items()}
    available = sorted(step for step, folder in _checkpoints(output).items()
                       if (folder / "pretrained_model" / "config.json").is_file())  # fmt: skip
    last = record.get("checkpoint_step") or max(available, default=None)  # a stopped run: its latest checkpoint
    cpu = {step: recorded[step] if step in recorded else step * record["cpu_s"] / last for step in available}
    if steps:
        missing = sorted(set(steps) - set(available))
        if missing:
            raise ValueError(
                f"--curve-steps {missing} have no checkpoint (with pretrained_model) in {output}; it has "
                f"{available}. Pass steps the run saved (multiples of --save-freq that were kept)."
            )
        chosen = set(steps)
    else:
        chosen = set(first_after_each_mark(list(cpu.items()), every_s or math.inf)) | ({last} & set(available))
    return [{"step": step, "cpu_s": round(cpu[step], 1), "estimated": step not in recorded}
            for step in available if step in chosen]  # fmt: skip


def curve(args, state: dict) -> None:
    """Cheap evaluations (``--curve-runs`` × ``--curve-episodes`` per task) of every run's learning-curve
    checkpoints, then ``<name>_curve.{json,md,png}``: success and progress against training CPU-minutes."""
    from lerobot_saivla.eval.metrics import PROGRESS_KEYS
    from lerobot_saivla.eval.runner import format_mean_std

    progress = [name for name, _ in PROGRESS_KEYS.values()]  # `saivla eval`'s progress short of success
    every_s = 60 * (args.curve_every_cpu_min or args.keep_every_cpu_min)
    points, jobs = {}, []
    for name, *_ in _runs(args):
        folders = _checkpoints(args.work_dir / "train" / name)
        points[name] = curve_points(args.work_dir / "train" / name, state["runs"][name], every_s, args.curve_steps)
        for point in points[name]:
            checkpoint = folders[point["step"]] / "pretrained_model"
            output = _eval_root(args, "eval_curve") / name / str(point["step"])
            command = _eval_command(args, state, name, checkpoint, output, args.curve_runs, args.curve_episodes)
            jobs.append((f"{output.parent.parent.name}_{name}_{point['step']}", command))  # eval_curve[@TAG]_…
    run_all(args, jobs)
    rows = []
    for name, variant, seed in _runs(args):
        for point in points[name]:
            result = json.loads(
                (_eval_root(args, "eval_curve") / name / str(point["step"]) / "results.json").read_text()
            )
            for suite in dict.fromkeys(task["suite"] for task in result["tasks"].values()):
                runs = [
                    run for task in result["tasks"].values() if task["suite"] == suite for run in task["runs"].values()
                ]
                row = {"variant": _label(args, variant), "seed": seed, "suite": suite, **point,
                       "cpu_min": point["cpu_s"] / 60}  # fmt: skip
                # progress metrics are absent from evaluations made before them
                for metric in ("success", "position_error_median", *(f"{n}_median" for n in progress), "jitter"):
                    row[metric] = pooled([run[metric] for run in runs if run.get(metric) is not None])
                rows.append(row)
    own = len(rows)
    for path in args.curve_include:  # earlier curves on the same axes, labelled with their report's name
        source = path.stem.removesuffix("_curve")
        rows += [{**row, "variant": f"{row['variant']} ({source})"} for row in json.loads(path.read_text())["rows"]
                 if not args.curve_include_variants or row["variant"] in args.curve_include_variants]  # fmt: skip
    labels = list(dict.fromkeys(row["variant"] for row in rows))
    lines = [
        f"# {args.name} learning curve: {' vs '.join(labels)} against training CPU-minutes",
        "",
        f"Command: `{command_line()}`  ",
        (
            f"Checkpoints: steps {', '.join(map(str, args.curve_steps))} (--curve-steps)"
            if args.curve_steps
            else f"Checkpoints: the first one after every {every_s / 60:g} CPU-minutes and the last one"
        )
        + f"; each evaluated with "
        f"{args.curve_runs} run(s) × {args.curve_episodes} episodes per task of {' '.join(args.tasks)} "
        f"({_view(args)} main view); mean ± std over the suite's (task, run) pairs. CPU-minutes marked * are "
        "estimated from the step (saved before the driver recorded them)."
        + (f" saivla inference overrides: {' '.join(args.saivla_eval_override)}." * bool(args.saivla_eval_override))
        + (
            f" Rows of earlier curves (their own commands, in their reports): "
            f"{', '.join(str(path) for path in args.curve_include)}; {len(rows) - own} rows." * bool(args.curve_include)
        ),
        "",
        "| suite | variant | seed | step | CPU-min | success % | position error cm | closest approach cm "
        "| object moved cm | object lifted cm | jitter |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for row in sorted(rows, key=lambda r: (r["suite"], r["variant"], r["seed"], r["step"])):
        lines.append(
            f"| {row['suite']} | {row['variant']} | {row['seed']} | {row['step']} | "
            f"{row['cpu_min']:.0f}{'*' * row['estimated']} | {format_mean_std(row['success'], 100, 1)} | "
            f"{format_mean_std(row['position_error_median'], 100, 2)} | "
            + "".join(f"{format_mean_std(row[f'{name}_median'], 100, 1)} | " for name in progress)
            + f"{format_mean_std(row['jitter'], 1, 3)} |"
        )
    stem = f"{args.name}_curve"
    _plot_curve(rows, args.output_dir / f"{stem}.png")
    lines += ["", f"![learning curve]({stem}.png)"]
    payload = {"command": command_line(), "rows": rows[:own], "included_rows": rows[own:], "state": state,
               "saivla_eval_override": args.saivla_eval_override, "eval_tag": args.eval_tag}  # fmt: skip
    write_report(args.output_dir, stem, payload, "\n".join(lines) + "\n")


def _plot_curve(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    suites = list(dict.fromkeys(row["suite"] for row in rows))
    panels = (("success", "success %"), ("closest_approach_median", "closest hand–object cm"),
              ("object_moved_median", "object moved cm"))  # fmt: skip
    figure, axes = plt.subplots(len(panels), len(suites), figsize=(5 * len(suites), 3 * len(panels)), squeeze=False)
    for column, suite in enumerate(suites):
        for line in dict.fromkeys((row["variant"], row["seed"]) for row in rows):
            points = sorted((r for r in rows if r["suite"] == suite and (r["variant"], r["seed"]) == line),
                            key=lambda r: r["cpu_min"])  # fmt: skip
            for axis, (metric, _) in zip(axes[:, column], panels, strict=True):
                axis.plot([r["cpu_min"] for r in points], [100 * r[metric]["mean"] for r in points], "o-",
                          label=f"{line[0]} s{line[1]}")  # fmt: skip
        for axis, (_, label) in zip(axes[:, column], panels, strict=True):
            axis.set(ylabel=label)
            axis.set_ylim(bottom=0, top=max(axis.get_ylim()[1], 5.0))  # cm panels: sub-mm noise reads as 0
        axes[0, column].set(title=suite, ylim=(-5, 105))
        axes[-1, column].set(xlabel="training CPU-minutes")
        axes[0, column].legend()
    figure.tight_layout()
    atomic_savefig(figure, path, dpi=100)
    plt.close(figure)


def report(args, state: dict) -> None:
    from lerobot_saivla.eval.runner import format_mean_std

    results = {
        name: json.loads((_eval_root(args, "eval") / name / "results.json").read_text()) for name, *_ in _runs(args)
    }
    first = next(iter(results.values()))
    rows = []
    for task in first["tasks"]:
        for variant in args.variants:
            names = [name for name, v, _ in _runs(args) if v == variant]
            row = {"task": task, "variant": _label(args, variant), "seeds": [state["runs"][n]["seed"] for n in names],
                   **pooled_task_metrics([results[n] for n in names], task)}  # fmt: skip
            row["train_steps"] = [state["runs"][n].get("checkpoint_step") for n in names]
            rows.append(row)
    budget_line = ", ".join(f"{name}: step {r.get('checkpoint_step')} at {_checkpoint_cpu_min(r)} CPU-min "
                            f"(trained {r['cpu_s'] / 60:.0f})" for name, r in state["runs"].items()
                            if name in results)  # fmt: skip
    lines = [
        f"# {args.name}: {' vs '.join(args.variants)} — same data, same CPU budget, same evaluation",
        "",
        f"Command: `{command_line()}`  ",
        f"Dataset `{args.dataset_root}`; training budget {args.budget_cpu_min:g} CPU-minutes per run (one thread, "
        f"batch {args.batch_size}{', bf16 autocast' * args.amp}; {budget_line}). "
        + (f"Stage-A cache built once in {state['cache']['wall_s'] / 60:.1f} min. " if state["cache"] else "")
        + f"Evaluation: {args.runs} runs × {args.episodes} episodes per task and seed, {_view(args)} main view; "
        "mean ± std "
        "over (seed, run) pairs."
        + (f" saivla inference overrides: {' '.join(args.saivla_eval_override)}." * bool(args.saivla_eval_override))
        + (f" saivla training overrides: {' '.join(args.saivla_train_override)}." * bool(args.saivla_train_override)),
        "",
        "| task | variant | seeds | success % | position error cm | jitter | jerk rad/s³ | f_fwd Hz | f_eff Hz "
        "| latency Cerebrum / Cerebellum ms | SR_cn |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for row in rows:
        latency = " / ".join("–" if v is None else f"{v:.1f}" for v in row["latency_ms"].values())
        lines.append(
            f"| {row['task']} | {row['variant']} | {len(row['seeds'])} | {format_mean_std(row['success'], 100, 1)} | "
            f"{format_mean_std(row['position_error_median'], 100, 2)} | {format_mean_std(row['jitter'], 1, 3)} | "
            f"{format_mean_std(row['jerk'], 1, 1)} | {row['f_fwd']:.2f} | {row['f_eff']:.1f} | {latency} | "
            f"{format_mean_std(row['sr_cn'], 1, 3)} |"
        )
    progress_rows = [row for row in rows if row["closest_approach_median"]["n"]]  # object tasks only
    if progress_rows:
        lines += [
            "",
            "Progress short of success (medians over each run's episodes, mean ± std over (seed, run) pairs; "
            "interventions as `saivla eval` counts them: safety events only since the hands' saturation counts apart):",
            "",
            "| task | variant | closest approach cm | object moved cm | object lifted cm | interventions % |",
            "| --- | --- | --- | --- | --- | --- |",
        ]
        for row in progress_rows:
            lines.append(
                f"| {row['task']} | {row['variant']} | {format_mean_std(row['closest_approach_median'], 100, 1)} | "
                f"{format_mean_std(row['object_moved_median'], 100, 1)} | "
                f"{format_mean_std(row['object_lifted_median'], 100, 1)} | "
                f"{format_mean_std(row['intervention_rate'], 100, 1)} |"
            )
    payload = {"command": command_line(), "budget_cpu_min": args.budget_cpu_min, "state": state, "rows": rows,
               "saivla_eval_override": args.saivla_eval_override,
               "saivla_train_override": args.saivla_train_override}  # fmt: skip
    write_report(args.output_dir, args.name, payload, "\n".join(lines) + "\n")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset-root", type=Path, required=True)
    parser.add_argument("--repo-id", default="local/saivla_standard")
    parser.add_argument("--work-dir", type=Path, required=True, help="Checkpoints, cache, logs, state.json.")
    parser.add_argument("--variants", nargs="+", default=["saivla", "act"], choices=sorted(VARIANTS))
    parser.add_argument("--seeds", type=int, nargs="+", default=[1000])
    parser.add_argument("--budget-cpu-min", type=float, default=180.0, help="Training CPU-minutes per run.")
    parser.add_argument("--parallel", type=int, default=2, help="Trainings / evaluations at a time.")
    parser.add_argument("--max-steps", type=int, default=100_000, help="lerobot-train --steps (the budget stops it).")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument(
        "--amp",
        action="store_true",
        help="Train every variant with bf16 autocast on the CPU (--policy.use_amp=true; saivla's CPU "
        "preset step ~1.6x faster, benchmarks/results/train_step.md). Evaluation follows the "
        "checkpoint's setting, as lerobot-eval does.",
    )
    parser.add_argument("--save-freq", type=int, default=250)
    parser.add_argument("--budget-grace-cpu-min", type=float, default=15.0,
                        help="A run past its budget trains on to its next checkpoint, at most this many CPU-minutes "
                        "more (0: stop at the budget, losing the steps since the last save).")  # fmt: skip
    parser.add_argument("--tasks", nargs="+", default=["put_in_pot:0,1,2", "move_by_distance:0,1,2"])
    parser.add_argument("--train-on-eval-tasks", action="store_true",
                        help="Train only on the dataset's episodes of the --tasks being evaluated.")  # fmt: skip
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--eval-batch-size", type=int, default=5)
    parser.add_argument("--episode-length", type=int, default=None, help="Evaluation horizon override (smoke runs).")
    parser.add_argument(
        "--eval-image-size",
        type=int,
        nargs=2,
        default=(256, 256),
        metavar=("H", "W"),
        help="The main view the evaluation renders (`saivla eval --image-size`): the dataset's size.",
    )
    parser.add_argument("--saivla-eval-override", nargs="+", default=[], metavar="NAME=VALUE",
                        help="Inference settings of the saivla variants' evaluation (saivla eval --policy-override), "
                        "e.g. reanchor_tolerance=0 for a checkpoint trained before it was the default.")  # fmt: skip
    parser.add_argument("--saivla-train-override", nargs="+", default=[], metavar="NAME=VALUE",
                        help="Policy settings of the saivla variants' first training launch (--policy.NAME=VALUE), "
                        "e.g. scheduler_decay_steps=20000 to size the LR schedule to a larger budget.")  # fmt: skip
    parser.add_argument("--keep-every-cpu-min", type=float, default=30.0,
                        help="Keep the first checkpoint after every this many CPU-minutes (its pretrained_model, for "
                        "the learning curve) and the last one; delete the others as training goes (0: keep only the "
                        "last).")  # fmt: skip
    parser.add_argument("--curve-every-cpu-min", type=float, default=None,
                        help="Learning-curve spacing (default: --keep-every-cpu-min).")  # fmt: skip
    parser.add_argument("--curve-steps", type=int, nargs="+", default=None, metavar="STEP",
                        help="Evaluate exactly these checkpoint steps of every run instead of the CPU spacing (e.g. "
                        "the equal-sample points of a screening: 4000 6250 at batch 32).")  # fmt: skip
    parser.add_argument("--curve-include", type=Path, nargs="+", default=[], metavar="CURVE_JSON",
                        help="Earlier <name>_curve.json reports whose rows join this curve's table and plot, labelled "
                        "with their report's name (e.g. a baseline's curve at the same CPU-minutes).")  # fmt: skip
    parser.add_argument("--curve-include-variants", nargs="+", default=[], metavar="VARIANT",
                        help="Only these variants' rows of the --curve-include reports (e.g. act saivla@sigma_delta; "
                        "default: all).")  # fmt: skip
    parser.add_argument("--eval-tag", default=None,
                        help="Evaluate into eval@TAG / eval_curve@TAG and label the rows variant@TAG: the same "
                        "checkpoints under other inference settings (with --saivla-eval-override).")  # fmt: skip
    parser.add_argument("--curve-runs", type=int, default=1)
    parser.add_argument("--curve-episodes", type=int, default=5)
    parser.add_argument("--stages", nargs="+", default=["cache", "train", "eval", "report"],
                        choices=["cache", "train", "eval", "report", "curve"])  # fmt: skip
    parser.add_argument("--name", default="saivla_vs_act", help="Report file stem in --output-dir.")
    parser.add_argument("--output-dir", type=Path, default=EXPERIMENT_RESULTS)
    args = parser.parse_args()
    args.work_dir.mkdir(parents=True, exist_ok=True)
    state = _load_state(args.work_dir)
    stages = (("cache", build_cache), ("train", train), ("eval", evaluate), ("report", report), ("curve", curve))
    for stage, run in stages:
        if stage in args.stages:
            print(f"[{stage}]", flush=True)
            run(args, state)
        if _STOP["requested"]:  # SIGTERM: the trainings stopped at a checkpoint; evaluating them is the rerun's job
            print("train_budget: stopped; rerun the same command to resume", flush=True)
            return


if __name__ == "__main__":
    main()
