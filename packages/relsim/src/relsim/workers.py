"""Worker processes of the host: spawned pools whose workers exit when their parent dies, however it dies.

Warp and threads do not survive fork, so workers are spawned; each is tied to its parent by Linux's
parent-death signal and, on every system, by a thread that polls the parent's pid.
"""

from __future__ import annotations

import concurrent.futures
import ctypes
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from contextlib import suppress
from typing import Any

#: How often a worker checks that its parent is alive where no parent-death signal exists [s].
PARENT_POLL_SECONDS = 1.0


def _exit_with_parent(parent: int) -> None:
    """Make this worker process exit when ``parent`` dies, even by ``kill -9`` (which runs no cleanup):
    Linux's parent-death signal, and on every system a thread that polls the parent's pid."""
    if sys.platform.startswith("linux"):
        with suppress(OSError, AttributeError):
            pr_set_pdeathsig = 1
            ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, int(signal.SIGKILL), 0, 0, 0)
    if os.getppid() != parent:  # it died before the signal was set up
        os._exit(1)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(PARENT_POLL_SECONDS)
        os._exit(1)

    threading.Thread(target=watch, name="relsim-parent-watch", daemon=True).start()


def _start_worker(parent: int, initializer: Callable[..., None] | None, initargs: tuple[Any, ...]) -> None:
    """The initializer of every worker process: first tie it to its parent, then the caller's setup."""
    _exit_with_parent(parent)
    if initializer is not None:
        initializer(*initargs)


def host_pool(
    workers: int, *, initializer: Callable[..., None] | None = None, initargs: tuple[Any, ...] = ()
) -> concurrent.futures.ProcessPoolExecutor:
    """A pool of ``workers`` spawned processes (warp and threads do not survive fork), each set up once by
    ``initializer(*initargs)`` and tied to this process: they exit when it dies, however it dies (on
    Linux the signal follows the thread that starts the pool, so start it from one that outlives it)."""
    context = multiprocessing.get_context("spawn")
    setup = (os.getpid(), initializer, initargs)
    return concurrent.futures.ProcessPoolExecutor(workers, mp_context=context, initializer=_start_worker, initargs=setup)
