"""Read whole episodes of low-dimensional features from a local LeRobotDataset v3 (for tokenizer calibration).

Only the parquet frames are read (no video decoding), one column set per file.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch


def load_episode_columns(root: str | Path, keys: Sequence[str]) -> dict[str, list[torch.Tensor]]:
    """{key: [episode tensor (T_i, width)]} for each requested column, episodes in index order."""
    import pandas as pd
    import pyarrow.parquet as pq

    files = sorted(Path(root, "data").glob("**/*.parquet"))
    if not files:
        raise FileNotFoundError(
            f"No parquet data files under {Path(root, 'data')}; expected a LeRobotDataset v3 root "
            "(pass --dataset.root=<dir> or set --policy.tokenizer_calibration explicitly)."
        )
    columns = ["episode_index", "frame_index", *keys]
    tables = []
    for file in files:
        table = pq.read_table(file)
        missing = [c for c in columns if c not in table.column_names]
        if missing:
            raise KeyError(f"{file} lacks the columns {missing}; it has {table.column_names}.")
        tables.append(table.select(columns).to_pandas())
    frames = pd.concat(tables, ignore_index=True).sort_values(["episode_index", "frame_index"])
    episodes: dict[str, list[torch.Tensor]] = {key: [] for key in keys}
    for _, episode in frames.groupby("episode_index", sort=True):
        for key in keys:
            values = np.stack([np.asarray(v, dtype=np.float64) for v in episode[key].to_numpy()])
            episodes[key].append(torch.from_numpy(values.reshape(len(episode), -1)))
    return episodes
