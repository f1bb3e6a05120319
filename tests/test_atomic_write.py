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


def test_atomic_savefig_writes_a_png_and_keeps_the_old_plot_when_saving_fails(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from lerobot_saivla.utils.io import atomic_savefig

    path = tmp_path / "plots" / "curve.png"  # the folder is made
    figure, axis = plt.subplots(figsize=(2, 2))
    axis.plot([0, 1], [1, 0])
    assert atomic_savefig(figure, path, dpi=50) == path
    old = path.read_bytes()
    assert old.startswith(b"\x89PNG\r\n\x1a\n")

    axis.set_title("$x^$")  # a mathtext syntax error: raised while rendering, after the temp file is open
    with pytest.raises(ValueError):
        atomic_savefig(figure, path, dpi=50)
    plt.close(figure)
    assert path.read_bytes() == old
    assert sorted(p.name for p in path.parent.iterdir()) == ["curve.png"]
