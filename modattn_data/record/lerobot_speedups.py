"""Cheaper ways for LeRobot to compute what it already computes, for the part writer and the merges.

Each function here replaces one LeRobot internal, in the calling process only, with a version that
gives the same result at less cost; each is measured in docs/record.md
(`benchmarks/record_breakdown.py`). Calling one twice installs it once; the context manager
`episode_metadata_from_arrow` puts LeRobot's function back when it ends; inside
`appends_written_once`, LeRobot's merge defers its appends (outside, and in other threads, LeRobot's
own functions run).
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


# OpenCV counts exactly in float32 up to 2**24 pixels per level; it takes at most 4 channels from a
# NumPy array (more would be read as extra columns).
_CV_MAX_PIXELS = 2**24
_CV_MAX_CHANNELS = 4


def level_counts(batch: np.ndarray) -> np.ndarray:
    """How many pixels of a (pixels, channels) `uint8` batch have each level: (channels, 256) int64.

    `cv2.calcHist` reads the interleaved channels in one pass, where `np.bincount` of each channel's
    strided view is slower: the whole statistics took 0.22 ms of CPU per 224 px frame against
    0.52 ms (benchmarks/record_breakdown.py, docs/record.md). Called from the part writer, which
    runs OpenCV on one thread (part_writer._serve): its default pool of one thread per core spins
    between calls.
    """
    pixels, channels = batch.shape
    if pixels >= _CV_MAX_PIXELS or channels > _CV_MAX_CHANNELS:
        return np.stack([np.bincount(batch[:, i], minlength=256) for i in range(channels)])
    import cv2

    image = np.ascontiguousarray(batch).reshape(1, pixels, channels)
    return np.stack([cv2.calcHist([image], [i], None, [256], [0, 256]).ravel() for i in range(channels)]).astype(np.int64)


def _running_stats_class():
    from lerobot.datasets.compute_stats import RunningQuantileStats

    class CountingQuantileStats(RunningQuantileStats):
        """LeRobot's `RunningQuantileStats`, which for 8-bit batches counts the 256 levels instead.

        LeRobot's streaming video encoder updates one of these with every frame of every camera,
        all its pixels, as a (pixels, channels) view of the height-width-channel frame. LeRobot's
        update converts that to float32, squares it and reduces it along the pixel axis (mean, mean
        of squares, minimum, maximum: slow strided reductions on this memory layout), then sorts
        each channel into its 5000-bin histogram. For a `uint8` batch this counts the 256 possible
        values of each channel (`level_counts`) and takes the minimum, maximum and moments from the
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
            counts = level_counts(batch)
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


class _ArrayImage:
    """What `Image.fromarray` gives LeRobot's encoder thread for an RGB frame: the frame itself."""

    __slots__ = ("array",)

    def __init__(self, array: np.ndarray):
        self.array = array


class _PILImage:
    """`PIL.Image` as LeRobot's video_utils sees it, but `fromarray` of an RGB `uint8` frame."""

    def __init__(self, real):
        self._real = real

    def fromarray(self, obj, *args, **kwargs):
        if not args and not kwargs and isinstance(obj, np.ndarray) and obj.dtype == np.uint8 and obj.ndim == 3 \
                and obj.shape[2] == 3:
            return _ArrayImage(obj)
        return self._real.fromarray(obj, *args, **kwargs)

    def __getattr__(self, name):
        return getattr(self._real, name)


class _VideoFrame:
    """`av.VideoFrame`, but `from_image` of an `_ArrayImage` straight from the array."""

    def __init__(self, real):
        self._real = real

    def from_image(self, image):
        if isinstance(image, _ArrayImage):
            return self._real.from_ndarray(np.ascontiguousarray(image.array), format="rgb24")
        return self._real.from_image(image)

    def __getattr__(self, name):
        return getattr(self._real, name)


class _AV:
    """The `av` module as LeRobot's video_utils sees it, with `_VideoFrame`."""

    def __init__(self, real):
        self._real = real
        self.VideoFrame = _VideoFrame(real.VideoFrame)

    def __getattr__(self, name):
        return getattr(self._real, name)


def encode_frames_from_arrays() -> None:
    """Make LeRobot's streaming encoder hand each RGB frame to PyAV without PIL.

    Its encoder thread turns every frame into a PIL image (`Image.fromarray`, a copy) and that into
    a PyAV frame (`VideoFrame.from_image`, which copies the image's bytes out again and then into
    the frame), a visible share of the writer's CPU in a profile. `VideoFrame.from_ndarray(frame,
    format="rgb24")` gives the same rgb24 frame in one copy,
    so the encoded video is the same (tests/test_record.py compares the packets). Only RGB `uint8`
    frames take the short way; anything else, and the rest of `PIL.Image` and `av`, is LeRobot's.
    """
    import lerobot.datasets.video_utils as video_utils

    if isinstance(video_utils.Image, _PILImage):
        return
    video_utils.Image = _PILImage(video_utils.Image)
    video_utils.av = _AV(video_utils.av)


def random_dataset_fingerprints() -> None:
    """Give each `datasets.Dataset` made in this process a random fingerprint instead of a hash.

    LeRobot's `save_episode` turns each episode's frames into a `datasets.Dataset`, whose fingerprint
    `datasets` makes by pickling the whole table with dill, a sixth of `save_episode`'s CPU in a
    profile. A fingerprint only names the cache files of
    transforms (`map`, `filter`) so that they can be found again; the part writer runs none, and
    `datasets` itself falls back to a random fingerprint when hashing fails. For the part-writer
    process only.
    """
    import datasets.arrow_dataset as arrow_dataset

    if getattr(arrow_dataset.generate_fingerprint, "__wrapped__", None) is not None:
        return
    hashed = arrow_dataset.generate_fingerprint

    def generate_fingerprint(dataset) -> str:
        return arrow_dataset.generate_random_fingerprint()

    generate_fingerprint.__wrapped__ = hashed
    arrow_dataset.generate_fingerprint = generate_fingerprint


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


class _PendingAppends(threading.local):
    """The appends that `aggregate_datasets` asked for in this thread, not yet written: for each
    destination file, the sources to add to it and their sizes as LeRobot measures them."""

    def __init__(self):
        self.active = False
        self.videos: dict[Path, list[Path]] = {}
        self.parquets: dict[Path, tuple[tuple, list]] = {}  # path -> (how to write it, data frames)
        self.extra_mb: dict[Path, float] = {}


_pending = _PendingAppends()
_aggregate_originals: dict[str, object] = {}
_aggregate_lock = threading.Lock()


def _deferred_concatenate_video_files(input_video_paths, output_video_path, *args, **kwargs):
    """`concatenate_video_files` as `aggregate_videos` calls it to append one source to a destination
    file ([destination, source] into destination): noted, for one concatenation at the end."""
    original = _aggregate_originals["concatenate_video_files"]
    paths = [Path(p) for p in input_video_paths]
    if not _pending.active or len(paths) != 2 or paths[0] != Path(output_video_path):
        return original(input_video_paths, output_video_path, *args, **kwargs)
    dst, src = paths
    _pending.videos.setdefault(dst, []).append(src)
    _pending.extra_mb[dst] = _pending.extra_mb.get(dst, 0.0) + _aggregate_originals["get_file_size_in_mb"](src)


def _deferred_get_file_size_in_mb(file_path) -> float:
    """A destination video's size with the appends noted for it (LeRobot decides by it when to start
    a new file)."""
    return _aggregate_originals["get_file_size_in_mb"](file_path) + _pending.extra_mb.get(Path(file_path), 0.0)


def _write_parquet(df, path: Path, how: tuple) -> None:
    """Write `df` as LeRobot's `append_or_create_parquet_file` writes the kind of file `how` names."""
    from lerobot.datasets.io_utils import to_parquet_one_row_group_per_episode, to_parquet_with_hf_images

    contains_images, hf_features, one_row_group_per_episode = how
    if contains_images:
        to_parquet_with_hf_images(df, path, features=hf_features)
    elif one_row_group_per_episode:
        to_parquet_one_row_group_per_episode(df, path)
    else:
        df.to_parquet(path)


def _read_parquet(path: Path, how: tuple):
    """Read `path` as LeRobot's `append_or_create_parquet_file` reads a destination before appending."""
    import datasets
    import pandas as pd

    return datasets.Dataset.from_parquet(str(path)).to_pandas() if how[0] else pd.read_parquet(path)


def _deferred_append_or_create_parquet_file(df, src_path, idx, max_mb, chunk_size, default_path,
                                            contains_images=False, aggr_root=None, hf_features=None,
                                            concatenate=True, one_row_group_per_episode=False):
    """LeRobot's `append_or_create_parquet_file` (aggregate.py), except that an append to an
    existing file is noted instead of read, concatenated and rewritten there and then; the file's
    size for the rotation check counts the noted appends' sizes."""
    from lerobot.datasets.io_utils import get_parquet_file_size_in_mb
    from lerobot.datasets.utils import update_chunk_file_indices

    if not _pending.active:
        return _aggregate_originals["append_or_create_parquet_file"](
            df, src_path, idx, max_mb, chunk_size, default_path, contains_images=contains_images,
            aggr_root=aggr_root, hf_features=hf_features, concatenate=concatenate,
            one_row_group_per_episode=one_row_group_per_episode)
    if aggr_root is None:
        raise ValueError("aggr_root must be provided.")
    how = (contains_images, hf_features, one_row_group_per_episode)
    dst_chunk, dst_file = idx["chunk"], idx["file"]
    dst_path = Path(aggr_root) / default_path.format(chunk_index=dst_chunk, file_index=dst_file)
    if not dst_path.exists():
        dst_path.parent.mkdir(parents=True, exist_ok=True)
        _write_parquet(df, dst_path, how)
        return idx, (dst_chunk, dst_file)
    src_size = get_parquet_file_size_in_mb(src_path)
    dst_size = get_parquet_file_size_in_mb(dst_path) + _pending.extra_mb.get(dst_path, 0.0)
    if not concatenate or dst_size + src_size >= max_mb:
        idx["chunk"], idx["file"] = update_chunk_file_indices(idx["chunk"], idx["file"], chunk_size)
        dst_chunk, dst_file = idx["chunk"], idx["file"]
        new_path = Path(aggr_root) / default_path.format(chunk_index=dst_chunk, file_index=dst_file)
        new_path.parent.mkdir(parents=True, exist_ok=True)
        _write_parquet(df, new_path, how)
    else:
        _pending.parquets.setdefault(dst_path, (how, []))[1].append(df)
        _pending.extra_mb[dst_path] = _pending.extra_mb.get(dst_path, 0.0) + src_size
    return idx, (dst_chunk, dst_file)


def _write_pending_appends() -> None:
    """Write every noted append: one concatenation per destination file."""
    import pandas as pd

    for dst, sources in _pending.videos.items():
        _aggregate_originals["concatenate_video_files"]([dst, *sources], dst, compatibility_check=True)
    for dst, (how, frames) in _pending.parquets.items():
        _write_parquet(pd.concat([_read_parquet(dst, how), *frames], ignore_index=True), dst, how)


@contextmanager
def appends_written_once():
    """While inside, `aggregate_datasets` in this thread writes each destination file once, at the
    end, instead of rewriting it for every source appended to it.

    LeRobot appends a source to a destination video by concatenating the whole destination and the
    source into a new file, and to a destination parquet file by reading it, concatenating and
    writing it again: merging n sources into one file rewrites it n - 1 times, about n²/2 sources'
    worth of copying. Inside, the appends are noted and, when the block ends without an error, each
    destination file is written once from its first source and the noted ones, with LeRobot's own
    concatenation and writers: the same rows and video packets (tests/test_record.py). The sizes
    that decide when LeRobot starts a new file count a noted append as its source's size, not as the
    size of the file that would have been written. After an error nothing noted is written (the
    destination is incomplete anyway).
    For the recorder's merges; other threads, and this one outside, use LeRobot's functions."""
    import lerobot.datasets.aggregate as aggregate

    replacements = {
        "concatenate_video_files": _deferred_concatenate_video_files,
        "get_file_size_in_mb": _deferred_get_file_size_in_mb,
        "append_or_create_parquet_file": _deferred_append_or_create_parquet_file,
    }
    with _aggregate_lock:
        if not _aggregate_originals:  # installed once; inactive threads go through to LeRobot's
            for name, replacement in replacements.items():
                _aggregate_originals[name] = getattr(aggregate, name)
                setattr(aggregate, name, replacement)
    if _pending.active:
        raise RuntimeError("appends_written_once does not nest")
    _pending.active = True
    try:
        yield
        _pending.active = False
        _write_pending_appends()
    finally:
        _pending.__init__()


def install() -> None:
    """The writer's (image embedding, image statistics, frames to the encoder, fingerprints): what
    the part-writer process runs before it writes anything. The merges use
    `episode_metadata_from_arrow` and `appends_written_once` where they run."""
    skip_needless_image_embedding()
    count_image_statistics()
    encode_frames_from_arrays()
    random_dataset_fingerprints()
