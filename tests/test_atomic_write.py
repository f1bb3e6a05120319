"""`atomic_write`: readers see the old file or the whole new one, and the file gets ordinary permissions."""

import os

import pytest

from lerobot_saivla.utils.io import atomic_write, atomic_write_json


def test_atomic_write_keeps_the_old_file_on_failure_and_uses_the_umask(tmp_path):
    path = tmp_path / "report.json"
    atomic_write_json(path, {"version": 1})
    mask = os.umask(0)
    os.umask(mask)
    assert os.stat(path).st_mode & 0o777 == 0o666 & ~mask  # not mkstemp's owner-only 0o600

    def crash(file):
        file.write('{"version": 2, "trunc')
        raise RuntimeError("killed mid-write")

    with pytest.raises(RuntimeError, match="killed mid-write"):
        atomic_write(path, crash)
    assert path.read_text().replace(" ", "").replace("\n", "") == '{"version":1}'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report.json"]  # no temp file left behind
