"""Writing recorded episodes to disk in a helper process, beside the simulation.

LeRobot encodes a streamed episode's video in a thread of the process that calls `add_frame`. That
thread shares Python's interpreter lock with the simulation loop (robosuite's controllers run in
Python at every physics substep) and slowed it by about a sixth here (docs/record.md). A
`PartWriter` owns the `LeRobotDataset` in its own process instead: the simulating process only
queues the frames, `FRAMES_PER_REQUEST` at a time (a pickle and a pipe write), and the writer calls
`add_frame`, `save_episode` and `finalize` exactly as the recorder did in-process. Camera images
travel through shared memory (`FrameSlots`) when the writer is forked: the simulating process copies
each image into a free slot and queues only the rest of the frame.

Each episode is written to `<part>.tmp` and renamed to `<part>` once complete, so a killed recording
never leaves a half-written part under a finished name.
"""

from __future__ import annotations

import logging
import mmap
import os
import queue
import shutil
import traceback
from pathlib import Path

import numpy as np

from modattn_data.record import lerobot_speedups
from modattn_data.record.processes import helper_init, lower_priority, process_context
from modattn_data.record.video_codecs import quiet_ffmpeg_log

logger = logging.getLogger(__name__)

REPLY_POLL_S = 1.0  # how often a waiting recorder checks that its writer is still alive
SAVES_IN_FLIGHT = 1  # episodes being written while the next one is simulated


SLOTS_BYTES = 64 * 2**20  # shared memory for camera images queued to one part writer
MIN_SLOTS, MAX_SLOTS = 8, 512  # frames that can wait for the writer (a 224 px camera gets 445)
# Frames sent to the writer per request. Each wake-up of the writer and of LeRobot's encoder thread
# costs CPU that the simulation shares: on frames 16 ms apart (a worker of two on two cores), a
# writer sent one frame per request spent 0.96-1.33 ms of CPU per frame, sent 32 at a time
# 0.83-0.86 ms (benchmarks/part_writer_batching.py, docs/record.md).
FRAMES_PER_REQUEST = 32


class PartWriterError(RuntimeError):
    pass


class _InSlot:
    """Stands in a queued frame for an image that waits in shared-memory slot `slot`."""

    __slots__ = ("slot",)

    def __init__(self, slot: int):
        self.slot = slot

    def __reduce__(self):
        return _InSlot, (self.slot,)


class FrameSlots:
    """A ring of shared-memory slots that carry camera images from the simulating process to its
    part writer, instead of pickling them through the writer's pipe.

    Sent through a `multiprocessing.Queue`, a 224 px image is pickled by the queue's feeder thread
    in the simulating process (a copy, under the interpreter lock the simulation needs), written to
    a pipe in pieces the writer must wake up to read, and unpickled there. Here the simulating
    process copies each image into the next free slot (`put`) and queues only the slot's number;
    the writer copies it out and frees the slot (`take`).
    A semaphore counts the free slots, so a simulation that gets more than the ring's frames ahead of
    its writer waits for it.

    The memory is an anonymous shared mapping inherited by a forked writer: nothing is left behind
    when either process dies. A writer that is spawned gets the images pickled as before.
    """

    def __init__(self, ctx, shapes: dict[str, tuple[int, ...]]):
        self.shapes = {key: tuple(int(n) for n in shape) for key, shape in shapes.items()}
        self._offsets, offset = {}, 0
        for key, shape in self.shapes.items():
            self._offsets[key] = offset
            offset += int(np.prod(shape))
        self.frame_bytes = max(offset, 1)
        self.slots = int(np.clip(SLOTS_BYTES // self.frame_bytes, MIN_SLOTS, MAX_SLOTS))
        self._memory = mmap.mmap(-1, self.frame_bytes * self.slots)
        self._free = ctx.Semaphore(self.slots)
        self._next = 0

    def _view(self, slot: int, key: str) -> np.ndarray:
        start = slot * self.frame_bytes + self._offsets[key]
        return np.ndarray(self.shapes[key], dtype=np.uint8, buffer=self._memory, offset=start)

    def put(self, frame: dict, writer_alive) -> dict:
        """The frame to queue: its images (`uint8`, of the slots' shapes) copied into the next slot,
        replaced by that slot's number. Waits for a free slot while `writer_alive()`."""
        keys = [k for k, shape in self.shapes.items()
                if isinstance(frame.get(k), np.ndarray) and frame[k].dtype == np.uint8 and frame[k].shape == shape]
        if not keys:
            return frame
        while not self._free.acquire(timeout=REPLY_POLL_S):
            if not writer_alive():
                raise PartWriterError("the part writer process died; finished episodes are kept, rerun with --resume")
        slot, self._next = self._next, (self._next + 1) % self.slots
        frame = dict(frame)
        for key in keys:
            np.copyto(self._view(slot, key), frame[key])
            frame[key] = _InSlot(slot)
        return frame

    def take(self, frame: dict) -> dict:
        """The frame with its images copied out of their slot, which is then free again."""
        slot = None
        for key, value in frame.items():
            if isinstance(value, _InSlot):
                slot = value.slot
                frame[key] = self._view(slot, key).copy()
        if slot is not None:
            self._free.release()
        return frame

    def close(self) -> None:
        self._memory.close()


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

    def __init__(self, background: bool = False, core: int | None = None,
                 image_shapes: dict[str, tuple[int, ...]] | None = None):
        """`background`: run the writer at the lowest CPU priority, for a recorder with a core to
        spare. It then writes while the simulation leaves a core idle (while the physics runs, the
        renderer's threads wait) and never delays a render thread. When the simulations keep every
        core busy it would only put its work off to the end of the recording. `core`: keep a
        background writer on that core (processes.helper_core). `image_shapes`: the frames' camera
        images ({feature: (height, width, channels)}), sent through `FrameSlots` when the writer
        is forked."""
        ctx = process_context()
        self._requests = ctx.Queue()
        self._replies = ctx.Queue()
        forked = ctx.get_start_method() == "fork"
        self._slots = FrameSlots(ctx, image_shapes) if image_shapes and forked else None
        self._process = ctx.Process(target=_serve, args=(self._requests, self._replies, background, core, self._slots),
                                    name="modattn-part-writer", daemon=True)
        self._process.start()
        self._in_flight = 0
        # frames not sent yet; never more than the ring's slots, which they hold until the writer reads them
        self._frames: list[dict] = []
        self._frames_per_request = min(FRAMES_PER_REQUEST, self._slots.slots) if self._slots else FRAMES_PER_REQUEST

    def _send(self, request: tuple) -> None:
        """Queue `request` after the frames that came before it."""
        self._send_frames()
        self._requests.put(request)

    def _send_frames(self) -> None:
        if self._frames:
            self._requests.put(("frames", self._frames))
            self._frames = []

    def begin(self, tmp: Path, create_kwargs: dict) -> None:
        self._send(("begin", str(tmp), create_kwargs))

    def add_frame(self, frame: dict) -> None:
        """Queue a frame; frames are sent FRAMES_PER_REQUEST at a time, and before any other request."""
        if self._slots is not None:
            frame = self._slots.put(frame, self._process.is_alive)
        self._frames.append(frame)
        if len(self._frames) >= self._frames_per_request:
            self._send_frames()

    def discard(self) -> None:
        self._send(("discard",))

    def save(self, tmp: Path, part: Path, extra_meta: dict[str, str]) -> None:
        """Save the episode, write `extra_meta` ({file name in meta/: text}) and rename tmp → part."""
        self._send(("save", str(tmp), str(part), extra_meta))
        self._in_flight += 1
        while self._in_flight > SAVES_IN_FLIGHT:
            self._wait()

    def abandon(self, tmp: Path) -> None:
        self._send(("abandon", str(tmp)))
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
            self._send(("close",))
            self._process.join(timeout)
        if self._process.is_alive():
            self._process.kill()
            self._process.join()
        self._requests.close()
        self._replies.close()
        if self._slots is not None:
            self._slots.close()


def _serve(requests, replies, background: bool, core: int | None, slots: FrameSlots | None = None) -> None:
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
        if kind == "frames" and slots is not None:
            request = (kind, [slots.take(frame) for frame in request[1]])  # frees their slots, whatever happens to the frames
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
            elif kind == "frames":
                for frame in request[1]:
                    ds.add_frame(frame)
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

