"""Cheaper ways for LeRobot to compute what it already computes, for the part writer and the merges.

Each function here replaces one LeRobot internal, in the calling process only, with a version that
gives the same result at less cost; each is measured in docs/record.md
(`benchmarks/record_breakdown.py`). Calling one twice installs it once; the context manager
`episode_metadata_from_arrow` puts LeRobot's function back when it ends.
"""

from __future__ import annotations

import threading
from contextlib import contextmanager
from pathlib import Path

import numpy as np


def skip_needless_image_embedding() -> None:
    """Make LeRobot's `save_episode` skip `embed_images` when no column holds images.

    `embed_images` runs a row-by-row `datasets.map` of `embed_table_storage` over each episode, which
    for a dataset without image features (cameras stored as videos) rebuilds every row unchanged:
    most of `save_episode`'s time for such an episode. With any image feature, LeRobot's function
    runs as before.
    """
    import lerobot.datasets.dataset_writer as dataset_writer
    from datasets.features.features import require_storage_embed

    lerobot_embed_images = getattr(dataset_writer.embed_images, "__wrapped__", dataset_writer.embed_images)

    def embed_images(dataset):
        if any(require_storage_embed(feature) for feature in dataset.features.values()):
            return lerobot_embed_images(dataset)
        return dataset

    embed_images.__wrapped__ = lerobot_embed_images
    dataset_writer.embed_images = embed_images


def _running_stats_class():
    from lerobot.datasets.compute_stats import RunningQuantileStats

    class CountingQuantileStats(RunningQuantileStats):
        """LeRobot's `RunningQuantileStats`, which for 8-bit batches counts the 256 levels instead.

        LeRobot's streaming video encoder updates one of these with every frame of every camera,
        all its pixels, as a (pixels, channels) view of the height-width-channel frame. LeRobot's
        update converts that to float32, squares it and reduces it along the pixel axis (mean, mean
        of squares, minimum, maximum: slow strided reductions on this memory layout), then sorts
        each channel into its 5000-bin histogram. For a `uint8` batch this counts the 256 possible
        values of each channel (`np.bincount`) and takes the minimum, maximum and moments from the
        counts. The counts pile up until the histograms are needed: when the range widens (LeRobot
        then re-bins its histograms; the pending counts are binned with the old edges first, as
        LeRobot binned those frames) and when the statistics are read. So the histograms, minimum
        and maximum are identical to LeRobot's. The mean and the mean of squares are summed
        exactly (float64) where LeRobot sums float32 squares, so the mean agrees to float32
        rounding and the standard deviation is, if anything, more accurate (tests/test_record.py
        checks both against float64). Any other dtype goes through LeRobot's code unchanged.
        """

        _LEVELS = np.arange(256, dtype=np.float32)
        _LEVELS_F64 = _LEVELS.astype(np.float64)

        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            self._pending = None  # (channels, 256) level counts not yet in the histograms

        def update(self, batch: np.ndarray) -> None:
            if batch.dtype != np.uint8 or batch.size == 0:
                self._bin_pending()
                return super().update(batch)
            batch = batch.reshape(-1, batch.shape[-1])
            num_elements, vector_length = batch.shape
            if self._count > 0 and vector_length != self._mean.size:
                raise ValueError("The length of new vectors does not match the initialized vector length.")
            counts = np.stack([np.bincount(batch[:, i], minlength=256) for i in range(vector_length)])
            present = counts > 0
            new_min = np.array([self._LEVELS[p][0] for p in present], dtype=np.float32)
            new_max = np.array([self._LEVELS[p][-1] for p in present], dtype=np.float32)
            batch_mean = (counts @ self._LEVELS_F64 / num_elements).astype(np.float32)
            batch_mean_of_squares = (counts @ self._LEVELS_F64**2 / num_elements).astype(np.float32)

            if self._count == 0:
                self._mean = batch_mean.copy()
                self._mean_of_squares = batch_mean_of_squares.copy()
                self._min = new_min
                self._max = new_max
                self._histograms = [np.zeros(self._num_quantile_bins) for _ in range(vector_length)]
                self._bin_edges = [
                    np.linspace(self._min[i] - 1e-10, self._max[i] + 1e-10, self._num_quantile_bins + 1)
                    for i in range(vector_length)
                ]
            else:
                changed = np.any(new_max > self._max) or np.any(new_min < self._min)
                self._max = np.maximum(self._max, new_max)
                self._min = np.minimum(self._min, new_min)
                if changed:
                    self._bin_pending()  # with the edges LeRobot binned those frames with
                    self._adjust_histograms()

            self._count += num_elements
            self._mean += (batch_mean - self._mean) * (num_elements / self._count)
            self._mean_of_squares += (batch_mean_of_squares - self._mean_of_squares) * (
                num_elements / self._count
            )
            self._pending = counts if self._pending is None else self._pending + counts

        def _bin_pending(self) -> None:
            """Add the pending level counts to the histograms (each level falls in the bin its
            pixels would)."""
            if self._pending is None:
                return
            for i, counts in enumerate(self._pending):
                hist, _ = np.histogram(self._LEVELS, bins=self._bin_edges[i], weights=counts)
                self._histograms[i] += hist
            self._pending = None

        def _compute_quantiles(self) -> list[np.ndarray]:
            self._bin_pending()
            return super()._compute_quantiles()

        @property
        def histograms(self) -> list[np.ndarray]:
            """The histograms so far (LeRobot keeps them in `_histograms`)."""
            self._bin_pending()
            return self._histograms

    CountingQuantileStats.__wrapped__ = RunningQuantileStats
    return CountingQuantileStats


def count_image_statistics() -> None:
    """Make LeRobot's streaming video encoder compute its per-frame image statistics from level counts.

    The encoder thread looks `RunningQuantileStats` up in `lerobot.datasets.compute_stats` when it
    starts; this puts `CountingQuantileStats` there (see its docstring: the same statistics, at a
    fraction of the CPU time; docs/record.md has the figures).
    """
    import lerobot.datasets.compute_stats as compute_stats

    if getattr(compute_stats.RunningQuantileStats, "__wrapped__", None) is not None:
        return
    compute_stats.RunningQuantileStats = _running_stats_class()


def _load_episodes_from_arrow(local_dir: Path):
    """LeRobot's `load_episodes` (io_utils), read with pyarrow instead of `Dataset.from_parquet`.

    LeRobot loads `meta/episodes/*/*.parquet` with `datasets.Dataset.from_parquet`, which prepares a
    memory-mapped arrow copy of every column through a `datasets` builder (and its feature checks
    over the nested statistics columns), then drops the `stats/*` columns. Merging the recorder's
    one-episode parts loads each part's metadata this way: about 0.1 s of CPU per part, most of a
    merge's time. This reads the same files in the same order, without the `stats/*` columns, into
    an in-memory `datasets.Dataset`: the same columns, features and rows (tests/test_record.py).
    """
    import datasets
    import pyarrow as pa
    import pyarrow.parquet as pq
    from datasets.fingerprint import Hasher
    from datasets.table import InMemoryTable
    from lerobot.datasets.utils import EPISODES_DIR

    pq_dir = Path(local_dir) / EPISODES_DIR
    paths = sorted(pq_dir.glob("*/*.parquet"))
    if not paths:
        raise FileNotFoundError(f"Provided directory does not contain any parquet file: {pq_dir}")
    columns = [name for name in pq.read_schema(paths[0]).names if not name.startswith("stats/")]
    table = pa.concat_tables([pq.read_table(path, columns=columns) for path in paths])
    # Without a fingerprint `datasets` makes one by pickling the whole table, which took longer than
    # reading it; the files' paths, sizes and modification times identify the table as well.
    fingerprint = Hasher.hash([(str(path), path.stat().st_size, path.stat().st_mtime_ns) for path in paths])
    return datasets.Dataset(InMemoryTable(table), fingerprint=fingerprint)


_metadata_lock = threading.Lock()
_metadata_users = 0


@contextmanager
def episode_metadata_from_arrow():
    """While inside, `LeRobotDatasetMetadata` in this process loads episode metadata with
    `_load_episodes_from_arrow` (same result, a fraction of the CPU time; docs/record.md). For the
    recorder's merges; LeRobot's loader is back once the last user leaves (threads may nest)."""
    global _metadata_users
    import lerobot.datasets.dataset_metadata as dataset_metadata

    with _metadata_lock:
        if _metadata_users == 0:
            _load_episodes_from_arrow.__wrapped__ = dataset_metadata.load_episodes
            dataset_metadata.load_episodes = _load_episodes_from_arrow
        _metadata_users += 1
    try:
        yield
    finally:
        with _metadata_lock:
            _metadata_users -= 1
            if _metadata_users == 0:
                dataset_metadata.load_episodes = _load_episodes_from_arrow.__wrapped__


def install() -> None:
    """The writer's two (image embedding and image statistics): what the part-writer process runs
    before it writes anything. The merges use `episode_metadata_from_arrow` where they run."""
    skip_needless_image_embedding()
    count_image_statistics()
