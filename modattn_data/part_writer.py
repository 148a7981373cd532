"""Writing recorded episodes to disk in a helper process, beside the simulation.

LeRobot encodes a streamed episode's video in a thread of the process that calls `add_frame`. That
thread shares Python's interpreter lock with the simulation loop (robosuite's controllers run in
Python at every physics substep) and slowed it by about a sixth here (docs/record.md). A
`PartWriter` owns the `LeRobotDataset` in its own process instead: the simulating process only
queues each frame (a pickle and a pipe write), and the writer calls `add_frame`, `save_episode` and
`finalize` exactly as the recorder did in-process.

Each episode is written to `<part>.tmp` and renamed to `<part>` once complete, so a killed recording
never leaves a half-written part under a finished name.
"""

from __future__ import annotations

import logging
import os
import queue
import shutil
import traceback
from pathlib import Path

from modattn_data import lerobot_speedups
from modattn_data.processes import helper_init, lower_priority, process_context
from modattn_data.video_codecs import quiet_ffmpeg_log

logger = logging.getLogger(__name__)

REPLY_POLL_S = 1.0  # how often a waiting recorder checks that its writer is still alive
SAVES_IN_FLIGHT = 1  # episodes being written while the next one is simulated


class PartWriterError(RuntimeError):
    pass


def discard_episode(ds) -> None:
    """`clear_episode_buffer`, without its 1 s wait.

    LeRobot 0.6.1 cancels a streaming-encoded episode by setting a stop event that each encoder
    thread only sees when its frame queue has been empty for 1 s. Queueing the end-of-episode
    sentinel first wakes the threads at once; LeRobot then discards their output as usual.
    """
    encoder = getattr(getattr(ds, "writer", None), "_streaming_encoder", None)
    for frames in getattr(encoder, "_frame_queues", {}).values():
        frames.put(None)
    ds.clear_episode_buffer()


class PartWriter:
    """One helper process that writes one part dataset per episode.

    Per episode call `begin(tmp, create_kwargs)` (`LeRobotDataset.create`'s arguments but `root`), then `add_frame(frame)` for each frame and `discard()` after a failed attempt,
    then `save(tmp, part, extra_meta)` or `abandon(tmp)`.

    `save` returns as soon as the request is queued, so that the simulation goes on with the next
    episode while this one's video is finished and its part written; at most one save is in flight
    (the next `save` waits for the previous one). `flush()` waits until every saved part is on disk;
    `close()` flushes first. A failed save is raised by the next `save`, `abandon` or `flush`.
    """

    def __init__(self, background: bool = False, core: int | None = None):
        """`background`: run the writer at the lowest CPU priority, for a recorder with a core to
        spare. It then writes while the simulation leaves a core idle (while the physics runs, the
        renderer's threads wait) and never delays a render thread. When the simulations keep every
        core busy it would only put its work off to the end of the recording. `core`: keep a
        background writer on that core (processes.helper_core)."""
        ctx = process_context()
        self._requests = ctx.Queue()
        self._replies = ctx.Queue()
        self._process = ctx.Process(target=_serve, args=(self._requests, self._replies, background, core),
                                    name="modattn-part-writer", daemon=True)
        self._process.start()
        self._in_flight = 0

    def begin(self, tmp: Path, create_kwargs: dict) -> None:
        self._requests.put(("begin", str(tmp), create_kwargs))

    def add_frame(self, frame: dict) -> None:
        self._requests.put(("frame", frame))

    def discard(self) -> None:
        self._requests.put(("discard",))

    def save(self, tmp: Path, part: Path, extra_meta: dict[str, str]) -> None:
        """Save the episode, write `extra_meta` ({file name in meta/: text}) and rename tmp → part."""
        self._requests.put(("save", str(tmp), str(part), extra_meta))
        self._in_flight += 1
        while self._in_flight > SAVES_IN_FLIGHT:
            self._wait()

    def abandon(self, tmp: Path) -> None:
        self._requests.put(("abandon", str(tmp)))
        self._in_flight += 1
        self.flush()

    def flush(self) -> None:
        """Wait until every saved episode is on disk."""
        while self._in_flight:
            self._wait()

    def _wait(self) -> None:
        """Collect one reply."""
        while True:
            try:
                status, detail = self._replies.get(timeout=REPLY_POLL_S)
                break
            except queue.Empty:
                if not self._process.is_alive():
                    raise PartWriterError(
                        f"the part writer process died (exit code {self._process.exitcode}); "
                        "finished episodes are kept, rerun with --resume"
                    ) from None
        self._in_flight -= 1
        if status != "ok":
            raise PartWriterError(f"writing the episode failed in the part writer:\n{detail}")

    def close(self, timeout: float = 30.0) -> None:
        """Flush, then stop the process. Raises a pending save's error after stopping it."""
        try:
            if self._process.is_alive():
                self.flush()
        finally:
            self._stop(timeout)

    def _stop(self, timeout: float) -> None:
        if self._process.is_alive():
            self._requests.put(("close",))
            self._process.join(timeout)
        if self._process.is_alive():
            self._process.kill()
            self._process.join()
        self._requests.close()
        self._replies.close()


def _serve(requests, replies, background: bool, core: int | None) -> None:
    helper_init()
    import cv2
    import datasets
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    datasets.disable_progress_bars()  # LeRobot's per-episode `map` bars would break up the recorder's bar
    lerobot_speedups.install()
    # The image statistics count levels with OpenCV (lerobot_speedups.level_counts). Its default pool
    # of one thread per core spins after each call, CPU taken from the simulation: one thread here.
    cv2.setNumThreads(1)
    quiet_ffmpeg_log()
    if background:
        lower_priority(core)  # frames wait in the queue; the simulation and its renderer go first
    ds = None
    error: str | None = None  # the first failure of the current episode, reported at save/abandon
    while True:
        request = requests.get()
        kind = request[0]
        if kind == "close":
            # Every reply is sent: leave without the interpreter's exit handlers, which can wait
            # on threads that libraries (the video codec, thread pools) leave behind.
            replies.close()
            replies.join_thread()
            os._exit(0)
        try:
            if kind == "begin":
                error = None
                tmp = Path(request[1])
                shutil.rmtree(tmp, ignore_errors=True)
                ds = LeRobotDataset.create(root=tmp, **request[2])
            elif error is not None:
                if kind in ("save", "abandon"):
                    replies.put(("error", error))
                    ds = None
            elif kind == "frame":
                ds.add_frame(request[1])
            elif kind == "discard":
                discard_episode(ds)
            elif kind == "save":
                _, tmp, part, extra_meta = request
                ds.save_episode()
                ds.finalize()
                ds = None
                for name, text in extra_meta.items():
                    (Path(tmp) / "meta" / name).write_text(text)
                os.replace(tmp, part)
                replies.put(("ok", None))
            elif kind == "abandon":
                ds.finalize()
                ds = None
                shutil.rmtree(request[1], ignore_errors=True)
                replies.put(("ok", None))
            else:
                raise ValueError(f"unknown part-writer request {kind!r}")
        except Exception:
            error = traceback.format_exc()
            logger.debug("part writer: %s", error)
            if kind in ("save", "abandon"):
                replies.put(("error", error))
                ds = None

