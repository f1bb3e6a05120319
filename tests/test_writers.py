"""One writer per output folder (issue: crash safety, item 2): `saivla generate`, `saivla cache build` and
`saivla eval` hold an flock'ed writer lock; a second writer is refused before it writes anything, a lock left by a
killed writer is taken over, and an evaluation folder two writers filled counts every episode once."""

import json
import logging
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from lerobot_saivla.utils.locks import OutputLockedError, exclusive_writer, held_by_another, lock_path_for

HOLD = """
import sys, time
from lerobot_saivla.utils.locks import exclusive_writer
with exclusive_writer(sys.argv[1], "test writer"):
    print("held", flush=True)
    time.sleep(600)
"""


def test_a_second_writer_is_refused_with_the_holders_pid_until_the_first_releases(tmp_path):
    output = tmp_path / "out"
    with exclusive_writer(output, "saivla eval") as lock:
        assert lock == lock_path_for(output) and json.loads(lock.read_text())["pid"] == os.getpid()
        with pytest.raises(
            OutputLockedError, match=rf"{output} is being written by another saivla eval \(pid {os.getpid()}"
        ):
            with exclusive_writer(output, "saivla eval"):
                pass
        assert held_by_another(output)["pid"] == os.getpid()
    assert held_by_another(output) is None and lock.read_text() == ""  # released cleanly: emptied
    with exclusive_writer(output, "saivla eval"):
        pass


def test_a_lock_left_by_a_killed_writer_is_taken_over(tmp_path, caplog):
    output = tmp_path / "dataset"
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(output)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(OutputLockedError, match=rf"pid {holder.pid}"):
            with exclusive_writer(output, "saivla generate"):
                pass
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait(timeout=30)
    with caplog.at_level(logging.WARNING, logger="lerobot_saivla.utils.locks"):
        with exclusive_writer(output, "saivla generate"):
            assert held_by_another(output)["pid"] == os.getpid()
    assert f"pid {holder.pid}" in caplog.text and "ended without releasing it" in caplog.text


def test_eval_and_generate_refuse_a_folder_another_writer_holds_before_writing(tmp_path):
    from lerobot_saivla.eval.runner import EvalConfig, evaluate
    from lerobot_saivla.recording.generate import GeneratorConfig, generate_dataset

    output = tmp_path / "eval"
    with exclusive_writer(output, "saivla eval"):
        with pytest.raises(OutputLockedError, match="another saivla eval"):
            evaluate(EvalConfig(policy_path=str(tmp_path / "no_checkpoint"), output_dir=output), progress=False)
    assert not output.exists()  # refused before anything was written
    root = tmp_path / "data"
    with exclusive_writer(root, "saivla generate"):
        with pytest.raises(OutputLockedError, match="another saivla generate"):
            generate_dataset(GeneratorConfig(root=root, episodes_per_task=1))
    assert not root.exists()


def test_cache_builds_of_one_manifest_are_exclusive_shards_are_not(tmp_path):
    from lerobot_saivla.cache.build import build_cache
    from lerobot_saivla.cache.store import shard_manifest_name

    output = tmp_path / "cache"
    with exclusive_writer(output / "manifest.json", "saivla cache build"):
        with pytest.raises(OutputLockedError, match="another saivla cache build"):
            build_cache(None, tmp_path / "no_dataset", output)
        with exclusive_writer(output / shard_manifest_name(0, 2), "saivla cache build"):  # another manifest
            assert held_by_another(output / shard_manifest_name(0, 2)) is not None


def test_an_evaluation_folder_two_writers_filled_counts_each_episode_once(tmp_path, caplog):
    from lerobot_saivla.eval.runner import read_episodes

    path = tmp_path / "episodes.jsonl"
    records = [{"suite": "put_in_pot", "task_id": 0, "run": run, "episode": episode, "success": bool(episode)}
               for run in range(2) for episode in range(3)]  # fmt: skip
    path.write_text("".join(json.dumps(r) + "\n" for r in records + records[:4]) + '{"suite": "put_in')
    with caplog.at_level(logging.WARNING, logger="lerobot_saivla.eval.runner"):
        unique = read_episodes(path)
    assert unique == records  # each once, the first record kept; the cut last line dropped
    assert "4 episodes more than once" in caplog.text


def test_the_cli_says_which_process_holds_the_folder(tmp_path):
    output = tmp_path / "eval"
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(output)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        result = subprocess.run(
            [str(Path(sys.executable).parent / "saivla"), "eval", "--policy-path", str(tmp_path / "ckpt"),
             "--output-dir", str(output), "--episodes", "1", "--runs", "1"],
            capture_output=True, text=True, timeout=600, env={**os.environ, "HF_HUB_OFFLINE": "1"},
        )  # fmt: skip
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait(timeout=30)
    assert result.returncode != 0
    assert f"pid {holder.pid}" in result.stderr and "another saivla eval" in result.stderr
