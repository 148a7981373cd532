"""Cheaper ways for LeRobot's writer to compute what it already computes, for the part writer.

Each function here replaces one LeRobot internal, in the calling process only, with a version that
gives the same result at less cost; both are measured in docs/record.md
(`benchmarks/record_breakdown.py`). Calling one twice installs it once.
"""

from __future__ import annotations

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
        """LeRobot's `RunningQuantileStats`, which for 8-bit batches counts the 256 levels first.

        LeRobot's streaming video encoder updates one of these with every frame of every camera,
        all its pixels, as a (pixels, channels) view of the height-width-channel frame. LeRobot's
        update converts that to float32, squares it and reduces it along the pixel axis (mean, mean
        of squares, minimum, maximum: slow strided reductions on this memory layout), then sorts
        each channel for its 5000-bin histogram. For a `uint8` batch this counts the 256 possible
        values of each channel once (`np.bincount`) and takes the histogram, minimum, maximum and
        moments from the counts. The histograms, minimum and maximum are identical to LeRobot's.
        The mean and the mean of squares are summed exactly (float64) where LeRobot sums float32
        squares, so the mean agrees to float32 rounding and the standard deviation is, if anything,
        more accurate (tests/test_record.py checks both against float64). Any other dtype goes
        through LeRobot's code unchanged.
        """

        _LEVELS = np.arange(256, dtype=np.float32)
        _LEVELS_F64 = _LEVELS.astype(np.float64)

        def update(self, batch: np.ndarray) -> None:
            if batch.dtype != np.uint8 or batch.size == 0:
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
                    self._adjust_histograms()

            self._count += num_elements
            self._mean += (batch_mean - self._mean) * (num_elements / self._count)
            self._mean_of_squares += (batch_mean_of_squares - self._mean_of_squares) * (
                num_elements / self._count
            )
            for i in range(vector_length):
                # The 256 levels, weighted by their counts, fall in the bins the pixels would.
                hist, _ = np.histogram(self._LEVELS, bins=self._bin_edges[i], weights=counts[i])
                self._histograms[i] += hist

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


def install() -> None:
    """Both of the above: what the part-writer process runs before it writes anything."""
    skip_needless_image_embedding()
    count_image_statistics()
