"""Small functions over a recorded dataset's episodes (before or after labelling)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from modattn_data.contract import SIM_TASK_INDEX, TASK_NAMES
from modattn_data.errors import DatasetError


def episode_tasks(root: Path | str) -> dict[int, str]:
    """{episode index: task name} of the LeRobot dataset at `root`, from its `sim.task_index`."""
    root = Path(root)
    files = sorted((root / "data").glob("*/*.parquet"))
    if not files:
        raise DatasetError(f"{root}: no data/*/*.parquet; is it a LeRobot dataset (written by `modattn-data record`)?")
    tasks: dict[int, str] = {}
    for f in files:
        try:
            df = pd.read_parquet(f, columns=["episode_index", SIM_TASK_INDEX])
        except (KeyError, ValueError) as e:  # pyarrow: a column it lacks
            raise DatasetError(f"{f}: no {SIM_TASK_INDEX!r} column ({e}); record the dataset with `modattn-data record`") from e
        first = df.groupby("episode_index", sort=True)[SIM_TASK_INDEX].first()
        for ep, value in first.items():
            tasks[int(ep)] = TASK_NAMES[int(np.asarray(value).ravel()[0])]
    return dict(sorted(tasks.items()))


def episodes_of_tasks(root: Path | str, tasks) -> list[int]:
    """The indices of the episodes of `root` whose task is one of `tasks` (names of TASK_NAMES)."""
    unknown = sorted(set(tasks) - set(TASK_NAMES))
    if unknown:
        raise DatasetError(f"unknown task(s) {', '.join(unknown)}; the tasks are {', '.join(TASK_NAMES)}")
    return [ep for ep, task in episode_tasks(root).items() if task in set(tasks)]
