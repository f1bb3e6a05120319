"""The Hugging Face Hub without a network, at its two boundaries; everything else is the real code path.

Downloads: `place_in_hf_cache` lays a folder out as a repo snapshot in a hub cache, which huggingface_hub reads
with HF_HUB_OFFLINE=1 exactly as after a download.

Uploads: `HfApi.create_repo` / `create_branch` / `upload_folder` write what would be uploaded into a local folder
instead of calling the Hub. In a test: ``with capture_uploads(folder): ...``. Around a console script, in a
subprocess: ``python -m tests.offline_hub CAPTURE_DIR lerobot-train ARGS...`` runs that entry point with its argv.

Each upload becomes ``CAPTURE_DIR/<n>/`` holding exactly the files `upload_folder` would send (its allow / ignore
patterns applied by huggingface_hub's own filter), and ``CAPTURE_DIR/commits.jsonl`` a line per commit.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import shutil
import sys
from pathlib import Path
from types import SimpleNamespace


def place_in_hf_cache(folder: Path, repo_id: str, cache_dir: Path, refs: tuple[str, ...] = ("main",)) -> str:
    """Lay ``folder`` out as a snapshot of ``repo_id`` in a Hugging Face hub cache, as a download would (refs/<ref>
    → commit, snapshots/<commit>/files); returns the commit hash."""
    digest = hashlib.sha1()
    for path in sorted(Path(folder).iterdir()):
        digest.update(path.name.encode() + path.read_bytes())
    commit = digest.hexdigest()
    repo = Path(cache_dir) / f"models--{repo_id.replace('/', '--')}"
    shutil.copytree(folder, repo / "snapshots" / commit)
    (repo / "refs").mkdir(parents=True, exist_ok=True)
    for ref in refs:
        (repo / "refs" / ref).write_text(commit)
    return commit


@contextlib.contextmanager
def capture_uploads(capture_dir: str | Path):
    from huggingface_hub import HfApi
    from huggingface_hub.utils import filter_repo_objects

    capture_dir = Path(capture_dir)
    capture_dir.mkdir(parents=True, exist_ok=True)

    def create_repo(self, repo_id, **kwargs):
        return SimpleNamespace(repo_id=repo_id, url=f"https://huggingface.co/{repo_id}")

    def create_branch(self, repo_id, branch, **kwargs):
        return None

    def upload_folder(self, *, repo_id, folder_path, allow_patterns=None, ignore_patterns=None, revision=None,
                      commit_message=None, **kwargs):  # fmt: skip
        folder = Path(folder_path)
        names = [str(p.relative_to(folder)) for p in sorted(folder.rglob("*")) if p.is_file()]
        kept = list(filter_repo_objects(names, allow_patterns=allow_patterns, ignore_patterns=ignore_patterns))
        index = len(list(capture_dir.glob("[0-9]*")))
        target = capture_dir / str(index)
        for name in kept:
            (target / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(folder / name, target / name)
        record = {"repo_id": repo_id, "revision": revision, "message": commit_message, "files": kept, "dir": index}
        with open(capture_dir / "commits.jsonl", "a") as file:
            file.write(json.dumps(record) + "\n")
        url = f"https://huggingface.co/{repo_id}/commit/{index:040d}"
        return SimpleNamespace(commit_url=url, repo_url=SimpleNamespace(url=f"https://huggingface.co/{repo_id}"))

    originals = {name: getattr(HfApi, name) for name in ("create_repo", "create_branch", "upload_folder")}
    HfApi.create_repo, HfApi.create_branch, HfApi.upload_folder = create_repo, create_branch, upload_folder
    try:
        yield capture_dir
    finally:
        for name, method in originals.items():
            setattr(HfApi, name, method)


def read_commits(capture_dir: str | Path) -> list[dict]:
    path = Path(capture_dir) / "commits.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines()] if path.is_file() else []


def _run_entry_point(capture_dir: str, name: str, args: list[str]) -> int:
    from importlib.metadata import entry_points

    (entry,) = entry_points(group="console_scripts", name=name)
    main = entry.load()
    sys.argv = [name, *args]
    with capture_uploads(capture_dir):
        return main() or 0


if __name__ == "__main__":
    sys.exit(_run_entry_point(sys.argv[1], sys.argv[2], sys.argv[3:]))
