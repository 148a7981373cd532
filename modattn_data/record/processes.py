"""Starting the recorder's helper processes safely and cheaply.

Helpers (recording workers, part writers, the shard merger) are forked when that is safe, so that
they inherit the imported libraries instead of importing robosuite, LeRobot and torch again (~7 s
per process on a 2-core machine), and spawned otherwise.
"""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading
from multiprocessing import get_context
from pathlib import Path

logger = logging.getLogger(__name__)

# Shared objects mapped once this process has opened an OpenGL driver (Mesa's DRI drivers, NVIDIA's
# GL core; OSMesa renders in-process). The EGL/GL dispatch libraries are loaded at import already.
_GL_DRIVER_MARKERS = ("_dri.so", "libnvidia-eglcore", "libnvidia-glcore", "libOSMesa")


def can_fork() -> bool:
    """Whether helper processes may be forked from this one: Linux, no other Python thread, and no
    OpenGL driver loaded (a forked child that renders hangs in Mesa, waiting for threads it lacks)."""
    if not sys.platform.startswith("linux") or threading.active_count() > 1:
        return False
    try:
        maps = Path("/proc/self/maps").read_text()
    except OSError:
        return False
    return not any(marker in maps for marker in _GL_DRIVER_MARKERS)


def process_context():
    """The multiprocessing context for a new helper: fork when `can_fork()`, else spawn (e.g. in a
    notebook that has rendered a scene before)."""
    if can_fork():
        _import_libraries()
        return get_context("fork")
    logger.debug("starting helper processes with spawn (this process has rendered or runs threads)")
    return get_context("spawn")


def _import_libraries() -> None:
    """What recording and merging import, loaded once in the parent before it forks."""
    import datasets  # noqa: F401
    import lerobot.datasets.aggregate  # noqa: F401
    import lerobot.datasets.lerobot_dataset  # noqa: F401

    import modattn_data.sim.episode  # noqa: F401


def die_with_parent() -> None:
    """Ask Linux to end this helper when its parent dies (even by SIGKILL), so that no orphan goes
    on writing parts behind a resumed recording's back."""
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        PR_SET_PDEATHSIG = 1
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    except (OSError, AttributeError):
        logger.debug("prctl(PR_SET_PDEATHSIG) unavailable; helpers may outlive a killed parent")


def helper_init() -> None:
    """Common start of every helper process: dies with its parent, leaves Ctrl-C to the parent."""
    die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    logging.basicConfig(level=logging.WARNING)
    logging.getLogger().setLevel(logging.WARNING)  # a forked helper inherits the parent's level


# Niceness of background helpers (part writers, the shard merger): they only need to keep up on
# average, while a render thread that waits for a core stalls the whole frame (docs/record.md).
BACKGROUND_NICENESS = 19


def lower_priority(core: int | None = None) -> None:
    """Run the caller at BACKGROUND_NICENESS and, given a `core`, on that core only. On Linux both
    belong to a thread: this sets the calling thread's and that of the threads it starts afterwards."""
    try:
        os.nice(BACKGROUND_NICENESS - os.nice(0))
    except OSError as e:
        logger.debug("could not lower the priority of a helper (%s)", e)
    if core is not None:
        try:
            os.sched_setaffinity(0, {core})
        except (OSError, AttributeError) as e:
            logger.debug("could not keep a helper on core %d (%s)", core, e)


def helper_core() -> int | None:
    """The core that a recording alone on the machine keeps its helpers on (part writer, shard
    merger): the last of this process's cores, or None with a single core or off Linux.

    Niceness alone leaves the scheduler free to run a background helper on any core, where a
    simulation thread that wakes may have to wait for it. Kept on one core, the helpers leave the
    others to the simulation's Python thread; the renderer's threads still use every core. In
    alternating runs of one recorder this was faster in most pairs (benchmarks/record_ab.py,
    docs/record.md). With several recorders on the machine no core is kept: their writers would
    share it.
    """
    try:
        cores = sorted(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return None
    return cores[-1] if len(cores) > 1 else None


def thread_budget(workers: int) -> int:
    """CPU threads each recording process may use: the machine's cores shared among the workers."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    return max(1, cores // max(1, workers))
