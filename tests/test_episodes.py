"""modattn_data.record.episodes: which episodes of a recording are of which task."""

from __future__ import annotations

import pandas as pd
import pytest

from modattn_data.errors import DatasetError
from modattn_data.record.episodes import episode_tasks, episodes_of_tasks


def _write(root, frames: dict) -> None:
    (root / "data" / "chunk-000").mkdir(parents=True)
    pd.DataFrame(frames).to_parquet(root / "data" / "chunk-000" / "file-000.parquet")


def test_tasks_of_the_episodes(tmp_path):
    # two frames per episode; episodes 0 and 2 pick, 1 put-down
    _write(tmp_path, {"episode_index": [0, 0, 1, 1, 2, 2], "sim.task_index": [[0], [0], [2], [2], [0], [0]]})
    assert episode_tasks(tmp_path) == {0: "pick", 1: "putdown", 2: "pick"}
    assert episodes_of_tasks(tmp_path, ["pick"]) == [0, 2]
    assert episodes_of_tasks(tmp_path, ["push"]) == []
    with pytest.raises(DatasetError, match="unknown task.*place.*the tasks are pick, push, putdown"):
        episodes_of_tasks(tmp_path, ["place"])


def test_not_a_recording(tmp_path):
    with pytest.raises(DatasetError, match="no data/\\*/\\*.parquet"):
        episode_tasks(tmp_path)
    _write(tmp_path, {"episode_index": [0]})
    with pytest.raises(DatasetError, match="no 'sim.task_index' column"):
        episode_tasks(tmp_path)
