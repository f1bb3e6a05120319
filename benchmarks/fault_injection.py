"""Fault injection (issue: crash safety, item 5): ``kill -9`` the five long-running writers at seeded random points,
resume them, and check that nothing finished was lost or counted twice and that every output either loads and
validates or is refused with a clear message.

Writers, each on tiny inputs (32² views, the demo's quick policy, the embedded tiny Cerebrum):

- ``generate``: `saivla generate` of a fresh dataset (``--durable-every 2``), killed, then ``--resume`` to the end.
- ``generate_resume``: `saivla generate --resume` extending a finished dataset, killed, then resumed again.
- ``cache_build``: `saivla cache build` (the policy's cadence), killed, then rerun (it resumes).
- ``eval``: `saivla eval` of a tiny checkpoint (one env per task, so episodes finish one by one), killed, rerun.
- ``lerobot_train``: LeRobot's `lerobot-train`, killed, then resumed from its last complete checkpoint
  (`lerobot_saivla.utils.checkpoints.last_complete_checkpoint`), or restarted when none was complete.

What "finished" means per writer: the episodes of the last durable point (generate), the episodes in the cache
manifest (cache build), the records in ``episodes.jsonl`` (eval), the checkpoints with every file LeRobot writes
(train). Each kill lands at a delay drawn uniformly between half the time at which the writer's uninterrupted run
(measured first, in the same run) first wrote into its output and that run's end, so most kills land while it
writes; a kill that lands after the writer ended is drawn again once and otherwise not counted.

    python -m benchmarks.fault_injection --kills-per-writer 10 --output-dir benchmarks/results
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import random
import shutil
import signal
import subprocess
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import NamedTuple

from tqdm import tqdm

from benchmarks.report import BENCHMARK_RESULTS, BIN, CPU_PRESET, command_line, write_report
from lerobot_saivla.recording.durable import durable_seeds

os.environ.setdefault("MUJOCO_GL", "egl")
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "MUJOCO_GL": "egl"}
REPO_ID = "local/fault_injection"
TASKS = "move_by_distance:2"
IMAGE_SIZE = ("32", "32")  # SVT-AV1 refuses smaller frames
GENERATE_EPISODES = 4
RESUME_EPISODES = 6  # generate_resume extends a finished GENERATE_EPISODES dataset to this many
EVAL_RUNS, EVAL_EPISODES, EVAL_LENGTH = 2, 2, 40
TRAIN_STEPS, TRAIN_SAVE_FREQ = 8, 2
WRITERS = ("generate", "generate_resume", "cache_build", "eval", "lerobot_train")


@dataclass
class Kill:
    """One kill and what the resume found."""

    writer: str
    trial: int
    delay_s: float | None  # None: killed at an event (tests), not after a delay
    finished_before: int = 0  # finished units (episodes, cache episodes, checkpoints) at the kill
    lost: int = 0  # finished units missing or changed after the resume
    double_counted: int = 0
    refusal: str | None = None  # the message a rerun stopped with (then the remedy it names was followed)
    unclear_failure: str | None = None  # a failure without a clear message, or an output that does not load
    orphans: int = 0  # child processes alive after the kill
    partial: int = 0  # partial units the kill left (dropped, rerun or overwritten)
    notes: list[str] = field(default_factory=list)


# Processes.


def process_children(pid: int) -> list[int]:
    """Pids of the processes whose parent is ``pid``."""
    children = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            children.append(int(stat.parent.name))
    return children


def process_alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie does not)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


class Killed(NamedTuple):
    running: bool  # the command still ran at the kill (else it had ended: nothing was killed)
    children: list[int]  # its child processes seen while it ran
    orphans: list[int]  # those alive 10 s after the kill (then killed, so they do not disturb what follows)


def run_and_kill(command: list[str], kill_when: Callable[[float], bool], timeout_s: float = 900) -> Killed:
    """Start ``command`` and SIGKILL it once ``kill_when(elapsed seconds)`` holds."""
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV)
    start, children = time.perf_counter(), set()
    try:
        while process.poll() is None and not kill_when(time.perf_counter() - start):
            if time.perf_counter() - start > timeout_s:
                raise TimeoutError(f"{command[:3]} neither ended nor reached its kill point in {timeout_s:.0f} s")
            children |= {child for child in process_children(process.pid) if process_alive(child)}
            time.sleep(0.05)
        running = process.poll() is None
    finally:
        process.send_signal(signal.SIGKILL)
        process.wait(timeout=60)
    for _ in range(100):  # the kernel delivers the children's death signal asynchronously
        if not any(process_alive(child) for child in children):
            break
        time.sleep(0.1)
    orphans = [child for child in children if process_alive(child)]
    for child in orphans:
        os.kill(child, signal.SIGKILL)
    return Killed(running, sorted(children), orphans)


def run(command: list[str], timeout_s: float = 1800) -> subprocess.CompletedProcess:
    return subprocess.run(command, capture_output=True, text=True, env=ENV, timeout=timeout_s)


def _message(result: subprocess.CompletedProcess) -> str:
    """The last meaningful line a failed command printed."""
    lines = [line.strip() for line in (result.stderr + result.stdout).splitlines() if line.strip()]
    return lines[-1][:300] if lines else f"exit status {result.returncode}, no output"


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# Commands.


def generate_command(root: Path, episodes: int, resume: bool = False) -> list[str]:
    return [str(BIN / "saivla"), "generate", "--root", str(root), "--repo-id", REPO_ID, "--tasks", TASKS,
            "--episodes-per-task", str(episodes), "--image-size", *IMAGE_SIZE, "--durable-every", "2",
            "--workers", "1", *(["--resume"] if resume else [])]  # fmt: skip


def policy_flags() -> list[str]:
    """The demo's quick policy (same architecture as the CPU preset, tiny widths) as `lerobot-train` flags."""
    from lerobot_saivla.demo import QUICK_POLICY, policy_override_flags

    return policy_override_flags(QUICK_POLICY)


def write_policy_config(path: Path) -> Path:
    """The quick policy as a train config file, for `saivla cache build --config`."""
    from lerobot_saivla.demo import QUICK_POLICY

    preset = json.loads(CPU_PRESET.read_text())
    path.write_text(json.dumps({"policy": {**preset["policy"], **QUICK_POLICY}}))
    return path


def cache_command(dataset: Path, output: Path, config: Path) -> list[str]:
    return [str(BIN / "saivla"), "cache", "build", "--dataset-root", str(dataset), "--repo-id", REPO_ID,
            "--output", str(output), "--config", str(config), "--batch-size", "4"]  # fmt: skip


def eval_command(checkpoint: Path, output: Path) -> list[str]:
    return [str(BIN / "saivla"), "eval", "--policy-path", str(checkpoint), "--output-dir", str(output),
            "--tasks", TASKS, "--runs", str(EVAL_RUNS), "--episodes", str(EVAL_EPISODES), "--batch-size", "1",
            "--image-size", *IMAGE_SIZE, "--episode-length", str(EVAL_LENGTH)]  # fmt: skip


def train_command(dataset: Path, output: Path) -> list[str]:
    return [str(BIN / "lerobot-train"), f"--config_path={CPU_PRESET}", f"--dataset.repo_id={REPO_ID}",
            f"--dataset.root={dataset}", f"--output_dir={output}", "--policy.device=cpu", f"--steps={TRAIN_STEPS}",
            f"--save_freq={TRAIN_SAVE_FREQ}", "--log_freq=2", "--batch_size=4", "--num_workers=0",
            "--wandb.enable=false", *policy_flags()]  # fmt: skip


def resume_train_command(checkpoint: Path) -> list[str]:
    return [str(BIN / "lerobot-train"), f"--config_path={checkpoint / 'pretrained_model' / 'train_config.json'}",
            "--resume=true"]  # fmt: skip


# What is finished.


def check_dataset(root: Path, episodes: int, kept_seeds: list[int], kill: Kill) -> None:
    """The resumed dataset loads with ``episodes`` episodes, every seed once, ``kept_seeds`` among them."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    try:
        dataset = LeRobotDataset(REPO_ID, root=root)
        meta = json.loads((root / "meta" / "saivla.json").read_text())
        frame = dataset[len(dataset) - 1]
    except Exception as error:  # any failure to load is the finding
        kill.unclear_failure = f"the resumed dataset does not load: {type(error).__name__}: {error}"[:300]
        return
    seeds = [episode["seed"] for episode in meta["episodes"]]
    kill.double_counted = len(seeds) - len(set(seeds))
    kill.lost = len(set(kept_seeds) - set(seeds))
    consistent = (dataset.meta.total_episodes == len(seeds) == episodes
                  and dataset.meta.total_frames == len(dataset) == sum(e["length"] for e in meta["episodes"])
                  and len(dataset.hf_dataset.unique("episode_index")) == episodes
                  and tuple(frame["observation.images.main"].shape[1:]) == tuple(map(int, IMAGE_SIZE)))  # fmt: skip
    if not consistent:
        kill.unclear_failure = (f"inconsistent dataset: {dataset.meta.total_episodes} episodes in info.json, "
                                f"{len(seeds)} in saivla.json, {episodes} expected")  # fmt: skip


def cache_episodes(output: Path) -> dict[str, str]:
    """{episode key: sha256} of the cache manifest's finished episodes (none without a manifest)."""
    try:
        return {key: entry["sha256"] for key, entry in json.loads((output / "manifest.json").read_text())
                ["episodes"].items()}  # fmt: skip
    except (OSError, ValueError, KeyError):
        return {}


def eval_records(output: Path) -> dict[tuple, dict]:
    from lerobot_saivla.eval.runner import EPISODES_FILE, episode_key, read_episodes

    return {episode_key(record): record for record in read_episodes(output / EPISODES_FILE)}


def complete_checkpoints(output: Path) -> dict[int, str]:
    """{step: sha256 of its weights} of the run's checkpoints with every file LeRobot writes."""
    from lerobot_saivla.utils.checkpoints import is_complete_checkpoint

    checkpoints = output / "checkpoints"
    if not checkpoints.is_dir():
        return {}
    return {int(path.name): _sha256(path / "pretrained_model" / "model.safetensors")
            for path in checkpoints.glob("[0-9]*") if path.name.isdigit() and is_complete_checkpoint(path)}  # fmt: skip


# Trials: kill, resume, check.


def _kill(kill: Kill, command: list[str], kill_when: Callable[[float], bool]) -> None:
    killed = run_and_kill(command, kill_when)
    kill.orphans = len(killed.orphans)
    if not killed.running:
        kill.notes.append("ended before the kill")


def trial_generate(work: Path, kill: Kill, kill_when: Callable[[float], bool], base: Path | None = None) -> Kill:
    """``generate`` (``base`` None: a fresh dataset) or ``generate_resume`` (``base``: a finished dataset, extended)."""
    root = work / "dataset"
    if base is not None:
        shutil.copytree(base, root)
    episodes = GENERATE_EPISODES if base is None else RESUME_EPISODES
    _kill(kill, generate_command(root, episodes, resume=base is not None), kill_when)
    kept = durable_seeds(root)
    kill.finished_before = len(kept)
    info = root / "meta" / "info.json"
    if info.is_file():
        kill.partial = max(0, json.loads(info.read_text())["total_episodes"] - len(kept))
    result = run(generate_command(root, episodes, resume=True))
    if result.returncode != 0:
        kill.refusal = _message(result)
        if "without --resume" not in kill.refusal:
            kill.unclear_failure = kill.refusal
            return kill
        shutil.rmtree(root)  # the remedy the refusal names: generate afresh
        result = run(generate_command(root, episodes))
        if result.returncode != 0:
            kill.unclear_failure = _message(result)
            return kill
    check_dataset(root, episodes, kept, kill)
    return kill


def _kill_and_rerun(
    kill: Kill,
    command: list[str],
    kill_when: Callable[[float], bool],
    finished: Callable[[], dict],
    partial: Callable[[], int] = lambda: 0,
) -> dict | None:
    """Kill ``command``, record what was ``finished()`` and ``partial()`` then, rerun it (a resume); returns the
    finished units seen at the kill, or None when the rerun failed (recorded as an unclear failure)."""
    _kill(kill, command, kill_when)
    before = finished()
    kill.finished_before, kill.partial = len(before), partial()
    result = run(command)
    if result.returncode != 0:
        kill.unclear_failure = _message(result)
        return None
    return before


def trial_cache(work: Path, kill: Kill, kill_when: Callable[[float], bool], dataset: Path, config: Path) -> Kill:
    from lerobot_saivla.cache.validate import validate_cache

    output = work / "cache"
    before = _kill_and_rerun(
        kill,
        cache_command(dataset, output, config),
        kill_when,
        lambda: cache_episodes(output),
        partial=lambda: len(list(output.glob("episodes/.*.tmp"))),
    )
    if before is None:
        return kill
    after = cache_episodes(output)
    kill.lost = sum(after.get(key) != sha for key, sha in before.items())
    problems = validate_cache(output)
    if problems or not json.loads((output / "manifest.json").read_text()).get("complete"):
        kill.unclear_failure = "; ".join(problems)[:300] or "the manifest is not complete after the rerun"
    return kill


def trial_eval(work: Path, kill: Kill, kill_when: Callable[[float], bool], checkpoint: Path) -> Kill:
    from lerobot_saivla.eval.runner import EPISODES_FILE

    output = work / "eval"
    before = _kill_and_rerun(kill, eval_command(checkpoint, output), kill_when, lambda: eval_records(output))
    if before is None:
        return kill
    after = eval_records(output)
    kill.lost = sum(after.get(key) != record for key, record in before.items())
    lines = [line for line in (output / EPISODES_FILE).read_text().splitlines() if line.strip()]
    counted = sum(run_["episodes"] for task in json.loads((output / "results.json").read_text())["tasks"].values()
                  for run_ in task["runs"].values())  # fmt: skip
    kill.double_counted = max(0, len(lines) - len(after)) + max(0, counted - len(after))
    if counted != EVAL_RUNS * EVAL_EPISODES or len(after) != counted:
        kill.unclear_failure = f"results.json counts {counted} episodes, {len(after)} recorded, " \
                               f"{EVAL_RUNS * EVAL_EPISODES} expected"  # fmt: skip
    return kill


def trial_train(work: Path, kill: Kill, kill_when: Callable[[float], bool], dataset: Path) -> Kill:
    from lerobot_saivla.utils.checkpoints import last_complete_checkpoint

    output = work / "train"
    _kill(kill, train_command(dataset, output), kill_when)
    before = complete_checkpoints(output)
    kill.finished_before = len(before)
    steps = [int(p.name) for p in (output / "checkpoints").glob("[0-9]*")] if (output / "checkpoints").is_dir() else []
    kill.partial = len(set(steps) - set(before))
    checkpoint = last_complete_checkpoint(output)
    if checkpoint is None:
        result = run(train_command(dataset, output))  # nothing to resume: LeRobot must refuse the existing folder
        if result.returncode != 0:
            kill.refusal = _message(result)
            if "already exists" not in kill.refusal and output.exists():
                kill.unclear_failure = kill.refusal
                return kill
            shutil.rmtree(output, ignore_errors=True)  # the remedy: start over (no checkpoint was finished)
            result = run(train_command(dataset, output))
    else:
        resumed_from = int(checkpoint.name)
        if resumed_from != max(before):
            kill.notes.append(f"resumed from {resumed_from}, newest complete {max(before)}")
        result = run(resume_train_command(checkpoint))
    if result.returncode != 0:
        kill.unclear_failure = _message(result)
        return kill
    after = complete_checkpoints(output)
    kept = {step: sha for step, sha in before.items() if checkpoint is not None and step <= int(checkpoint.name)}
    kill.lost = sum(after.get(step) != sha for step, sha in kept.items())
    final = output / "checkpoints" / f"{TRAIN_STEPS:06d}" / "training_state" / "training_step.json"
    if TRAIN_STEPS not in after or json.loads(final.read_text())["step"] != TRAIN_STEPS:
        kill.unclear_failure = f"no complete step-{TRAIN_STEPS} checkpoint after the resume"
    return kill


# The campaign.


@dataclass
class Inputs:
    """What the trials run on, made once: a finished dataset, a policy config, a trained checkpoint."""

    dataset: Path
    config: Path
    checkpoint: Path
    clean_wall_s: dict[str, float]
    first_output_s: dict[str, float]  # when the uninterrupted run first wrote into its output


def _written_since(folder: Path, start: float) -> bool:
    """Whether a file under ``folder`` was written after ``start`` (wall-clock seconds)."""
    return folder.is_dir() and any(p.stat().st_mtime >= start for p in folder.rglob("*") if p.is_file())


def prepare(work: Path) -> Inputs:
    """Make the inputs and time each writer's uninterrupted run: its wall time and when it first wrote into its
    output (the kill delays are drawn between half of that and the end)."""
    clean: dict[str, float] = {}
    first: dict[str, float] = {}

    def timed(name: str, command: list[str], output: Path) -> None:
        start, wall_start = time.perf_counter(), time.time()
        process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=ENV)
        while process.poll() is None and name not in first:
            if _written_since(output, wall_start):
                first[name] = time.perf_counter() - start
            time.sleep(0.1)
        log = process.communicate()[0]
        if process.returncode != 0:
            raise RuntimeError(f"the uninterrupted {name} failed: {log[-2000:]}")
        clean[name] = time.perf_counter() - start
        first.setdefault(name, clean[name])
        tqdm.write(f"uninterrupted {name}: {clean[name]:.1f} s, first output at {first[name]:.1f} s")

    dataset = work / "inputs" / "dataset"
    timed("generate", generate_command(dataset, GENERATE_EPISODES), dataset)
    extended = work / "inputs" / "extended"
    shutil.copytree(dataset, extended)
    timed("generate_resume", generate_command(extended, RESUME_EPISODES, resume=True), extended)
    config = write_policy_config(work / "inputs" / "policy.json")
    timed("cache_build", cache_command(dataset, work / "inputs" / "cache", config), work / "inputs" / "cache")
    train = work / "inputs" / "train"
    timed("lerobot_train", train_command(dataset, train), train)
    checkpoint = train / "checkpoints" / "last" / "pretrained_model"
    timed("eval", eval_command(checkpoint, work / "inputs" / "eval"), work / "inputs" / "eval")
    return Inputs(dataset, config, checkpoint, clean, first)


def trial(writer: str, work: Path, kill: Kill, kill_when: Callable[[float], bool], inputs: Inputs) -> Kill:
    if writer == "generate":
        return trial_generate(work, kill, kill_when)
    if writer == "generate_resume":
        return trial_generate(work, kill, kill_when, base=inputs.dataset)
    if writer == "cache_build":
        return trial_cache(work, kill, kill_when, inputs.dataset, inputs.config)
    if writer == "eval":
        return trial_eval(work, kill, kill_when, inputs.checkpoint)
    if writer == "lerobot_train":
        return trial_train(work, kill, kill_when, inputs.dataset)
    raise ValueError(f"unknown writer {writer!r}; expected one of {', '.join(WRITERS)}")


def campaign(work: Path, kills_per_writer: int, seed: int, writers: tuple[str, ...] = WRITERS) -> dict:
    inputs = prepare(work)
    kills: list[Kill] = []
    with tqdm(total=kills_per_writer * len(writers), desc="kills", unit="kill") as progress:
        for writer in writers:
            rng = random.Random(f"{seed}:{writer}")
            for index in range(kills_per_writer):
                for attempt in range(2):  # a kill that lands after the writer ended is drawn again once
                    delay = rng.uniform(0.5 * inputs.first_output_s[writer], inputs.clean_wall_s[writer])
                    folder = work / "trials" / f"{writer}_{index:02d}_{attempt}"
                    kill = trial(writer, folder, Kill(writer, index, round(delay, 2)), lambda t, d=delay: t >= d,
                                 inputs)  # fmt: skip
                    shutil.rmtree(folder, ignore_errors=True)
                    if "ended before the kill" not in kill.notes:
                        break
                kills.append(kill)
                progress.update()
                progress.set_postfix_str(f"{writer}: lost {sum(k.lost for k in kills)}")
    timing = {"clean_wall_s": inputs.clean_wall_s, "first_output_s": inputs.first_output_s}
    return {"inputs": timing, "kills": [asdict(kill) for kill in kills]}


def summarize(kills: list[dict]) -> dict[str, dict]:
    rows = {}
    for writer in WRITERS:
        mine = [k for k in kills if k["writer"] == writer and "ended before the kill" not in k["notes"]]
        if not mine:
            continue
        rows[writer] = {
            "kills": len(mine),
            "finished_at_kill": sum(k["finished_before"] for k in mine),
            "partial_at_kill": sum(k["partial"] for k in mine),
            "lost": sum(k["lost"] for k in mine),
            "double_counted": sum(k["double_counted"] for k in mine),
            "refused_with_message": sum(k["refusal"] is not None and k["unclear_failure"] is None for k in mine),
            "unclear_failures": sum(k["unclear_failure"] is not None for k in mine),
            "orphans": sum(k["orphans"] for k in mine),
        }
    return rows


UNITS = {"generate": "episodes (durable)", "generate_resume": "episodes (durable)", "cache_build": "cache episodes",
         "eval": "evaluated episodes", "lerobot_train": "checkpoints"}  # fmt: skip


def markdown(report: dict) -> str:
    rows = report["summary"]
    lines = [
        "# Fault injection: kill -9 the writers, resume, check",
        "",
        f"Command: `{report['command']}`  ",
        f"Machine: {report['machine']}; seed {report['seed']}; kill delays uniform between half the time the writer's "
        "uninterrupted run first wrote into its output and that run's end (below); a kill landing after the writer "
        "ended is drawn again once, else not counted.",
        "",
        "| writer | finished unit | kills | finished at the kill | partial at the kill | lost | counted twice | "
        "refused with a message (remedy followed) | unclear failures | orphan processes |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for writer, row in rows.items():
        lines.append(f"| {writer} | {UNITS[writer]} | {row['kills']} | {row['finished_at_kill']} | "
                     f"{row['partial_at_kill']} | {row['lost']} | {row['double_counted']} | "
                     f"{row['refused_with_message']} | {row['unclear_failures']} | {row['orphans']} |")  # fmt: skip
    total = {key: sum(row[key] for row in rows.values()) for key in next(iter(rows.values()))} if rows else {}
    if total:
        lines.append(f"| **all** | | **{total['kills']}** | {total['finished_at_kill']} | {total['partial_at_kill']} | "
                     f"**{total['lost']}** | **{total['double_counted']}** | {total['refused_with_message']} | "
                     f"**{total['unclear_failures']}** | {total['orphans']} |")  # fmt: skip
    first = report["inputs"]["first_output_s"]
    walls = ", ".join(
        f"{w} {s:.0f} s (first output {first[w]:.0f} s)" for w, s in report["inputs"]["clean_wall_s"].items()
    )
    lines += ["", f"Uninterrupted wall times: {walls}.", ""]
    refusals = sorted({k["refusal"] for k in report["kills"] if k["refusal"]})
    if refusals:
        lines += ["Messages the reruns stopped with (each followed by the remedy it names):", ""]
        lines += [f"- `{message}`" for message in refusals] + [""]
    failures = [k for k in report["kills"] if k["unclear_failure"]]
    if failures:
        lines += ["Unclear failures:", ""]
        lines += [f"- {k['writer']} #{k['trial']} (delay {k['delay_s']} s): {k['unclear_failure']}" for k in failures]
        lines.append("")
    notes = [f"{k['writer']} #{k['trial']}: {note}" for k in report["kills"] for note in k["notes"]]
    if notes:
        lines += ["Notes:", ""] + [f"- {note}" for note in notes] + [""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--kills-per-writer", type=int, default=10)
    parser.add_argument("--writers", nargs="+", default=list(WRITERS), choices=WRITERS)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--work-dir", type=Path, default=None, help="Scratch folder (default: a temporary one).")
    parser.add_argument("--output-dir", type=Path, default=BENCHMARK_RESULTS)
    parser.add_argument("--name", default="fault_injection")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="fault_injection_") as scratch:
        work = args.work_dir or Path(scratch)
        result = campaign(work, args.kills_per_writer, args.seed, tuple(args.writers))
    report = {
        "command": command_line(),
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
        "seed": args.seed,
        **result,
        "summary": summarize(result["kills"]),
    }
    write_report(args.output_dir, args.name, report, markdown(report))


if __name__ == "__main__":
    main()
