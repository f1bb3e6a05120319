"""`saivla generate` killed with SIGKILL (issue: crash safety, item 1): every episode finished before the last
durable point (``--durable-every``) is kept, partial ones are dropped, ``--resume`` after any kill yields a dataset
that loads with no seed recorded twice, and the simulation workers die with the generator."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks.fault_injection import Killed, run_and_kill
from lerobot_saivla.recording.durable import DURABLE_FILE, durable_seeds

SAIVLA = str(Path(sys.executable).parent / "saivla")
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl"}
EPISODES = 5


def _command(root: Path, *extra: str) -> list[str]:
    return [SAIVLA, "generate", "--root", str(root), "--repo-id", "local/killed", "--tasks", "move_by_distance:2",
            "--episodes-per-task", str(EPISODES), "--image-size", "32", "32", "--durable-every", "2",
            *extra]  # fmt: skip


def _durable_episodes(root: Path) -> int:
    return len(durable_seeds(root))


def _once_then(condition, delay_s: float):
    """A `run_and_kill` trigger: ``delay_s`` seconds after ``condition()`` first holds."""
    since: list[float] = []

    def kill_when(elapsed: float) -> bool:
        if not since and condition():
            since.append(elapsed)
        return bool(since) and elapsed >= since[0] + delay_s

    return kill_when


def _run_and_kill(command: list[str], root: Path, kill_after_durable: int) -> Killed:
    """Run ``command``, SIGKILL it 1 s after its durable point holds ``kill_after_durable`` episodes (into the next
    episode: a partial one for the kill to cut)."""
    killed = run_and_kill(command, _once_then(lambda: _durable_episodes(root) >= kill_after_durable, 1.0))
    assert killed.running, "the generator ended before the kill point"
    return killed


@pytest.mark.integration
def test_kill_9_during_generate_and_during_resume_loses_nothing_finished(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path / "data"
    killed = _run_and_kill(_command(root, "--workers", "2"), root, kill_after_durable=2)
    assert killed.children and not killed.orphans, "workers outlived the killed generator"

    _run_and_kill(_command(root, "--workers", "1", "--resume"), root, kill_after_durable=4)  # killed while resuming
    kept = _durable_episodes(root)
    assert kept >= 4
    result = subprocess.run(_command(root, "--workers", "1", "--resume"), capture_output=True, text=True, env=ENV,
                            timeout=900)  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]

    dataset = LeRobotDataset("local/killed", root=root)
    meta = json.loads((root / "meta" / "saivla.json").read_text())
    assert dataset.meta.total_episodes == len(meta["episodes"]) == EPISODES
    seeds = [episode["seed"] for episode in meta["episodes"]]
    assert len(set(seeds)) == EPISODES  # no seed recorded twice
    assert [episode["episode_index"] for episode in meta["episodes"]] == list(range(EPISODES))
    assert dataset.meta.total_frames == len(dataset) == sum(episode["length"] for episode in meta["episodes"])
    assert len(dataset.hf_dataset.unique("episode_index")) == EPISODES
    frame = dataset[len(dataset) - 1]
    assert frame["observation.images.main"].shape == (3, 32, 32)
    assert sorted(i for split in meta["splits"].values() for i in split) == list(range(EPISODES))  # one split each


@pytest.mark.integration
def test_a_kill_before_the_first_episode_resumes_from_the_empty_dataset(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path / "data"
    command = [SAIVLA, "generate", "--root", str(root), "--repo-id", "local/early", "--tasks", "move_by_distance:2",
               "--episodes-per-task", "2", "--image-size", "32", "32", "--workers", "1"]  # fmt: skip
    # 2 s after the durable point recorded right after LeRobot created the folder: inside the first episode
    assert run_and_kill(command, _once_then((root / DURABLE_FILE).is_file, 2.0)).running
    assert _durable_episodes(root) == 0
    result = subprocess.run([*command, "--resume"], capture_output=True, text=True, env=ENV, timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]
    assert LeRobotDataset("local/early", root=root).meta.total_episodes == 2


def test_a_folder_killed_while_being_created_is_refused_with_what_to_do(tmp_path):
    from lerobot_saivla.recording.generate import GeneratorConfig, generate_dataset

    root = tmp_path / "data"
    (root / "meta").mkdir(parents=True)  # LeRobot had made the folder, not yet meta/info.json
    with pytest.raises(ValueError, match=r"no meta/info\.json: a generator was killed .* without --resume"):
        generate_dataset(GeneratorConfig(root=root, resume=True, episodes_per_task=1, image_size=(32, 32)))
