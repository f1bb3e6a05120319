"""The `saivla cerebrum` command (the README's main job until the demo lands)."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

SAIVLA = str(Path(sys.executable).parent / "saivla")


def _saivla(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([SAIVLA, *args], capture_output=True, text=True, timeout=300)


def test_cerebrum_command_prints_per_layer_feature_shapes():
    result = _saivla("cerebrum", "--instruction", "Put the red cube into the pot", "--image-size", "64", "64")
    assert result.returncode == 0, result.stderr
    lines = {
        m.group(1): m.groups()
        for m in re.finditer(r"(early|mid|late)\s+layer\s+(\d+)/6\s+shape \(1, (\d+), 64\)\s+float16", result.stdout)
    }
    assert [lines[role][1] for role in ("early", "mid", "late")] == ["1", "4", "6"]
    tokens = int(re.search(r"Tokens: (\d+)", result.stdout).group(1))
    assert {lines[role][2] for role in lines} == {str(tokens)}
    assert '"goal": "put the red cube into the pot"' in result.stdout


def test_cerebrum_command_reads_an_image_file(tmp_path):
    from PIL import Image

    path = tmp_path / "frame.png"
    Image.new("RGB", (96, 80), (200, 30, 30)).save(path)
    result = _saivla(
        "cerebrum", "--image", str(path), "--image-size", "64", "64", "--template", "concise", "--layers", "0", "-1"
    )
    assert result.returncode == 0, result.stderr
    assert "what the robot do to :put the red cube into the pot" in result.stdout
    assert re.search(r"layer\s+0/6\s+shape \(1, \d+, 64\)", result.stdout)
    assert re.search(r"layer\s+6/6\s+shape \(1, \d+, 64\)", result.stdout)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--layers", "9"), "valid indices are 0..6"),
        (("--image", "/no/such.png"), "does not exist"),
    ],
)
def test_cerebrum_command_bad_input_exits_2_with_a_clear_message(args, message):
    result = _saivla("cerebrum", "--image-size", "64", "64", *args)
    assert result.returncode == 2
    assert message in result.stderr


def test_generate_command_writes_a_dataset_and_reports_bad_input(tmp_path):
    result = _saivla(
        "generate", "--root", str(tmp_path / "d"), "--tasks", "move_by_distance:9@1", "--image-size", "16", "16",
        "--no-video", "--workers", "1",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    assert re.search(r"Wrote 1 episodes to .*d \(1 attempts, 0 expert failures", result.stdout)
    assert (tmp_path / "d" / "meta" / "saivla.json").exists()
    again = _saivla("generate", "--root", str(tmp_path / "d"), "--tasks", "move_by_distance:9@1")
    assert again.returncode == 2 and "already exists. Pass --resume" in again.stderr
    bad = _saivla("generate", "--root", str(tmp_path / "e"), "--seed-start", "12")
    assert bad.returncode == 2 and "seed_start must be ≥ 1000000" in bad.stderr
