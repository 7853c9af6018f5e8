"""Worker pools that use one thread per process, started from a clean process.

OpenCV's and BLAS's own thread pools oversubscribe the cores when several worker
processes each start them (measured: PyTorch training beside them ran 3-10x
slower), so each worker limits them to one thread.

Workers come from a fork server, not a fork of the caller: a child forked while
one of the caller's threads holds a lock hangs forever. That was seen with ONNX
Runtime sessions (a test that failed kept its sessions, and the next test's fork
hung CI) and with OpenCV's pool (`cv2.setNumThreads` in a child forked after the
parent used it). The cost: tasks, their results and `initargs` are pickled, and
the worker functions must live at a module's top level.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
from collections.abc import Callable


def _child_init(initializer: Callable | None, initargs: tuple) -> None:
    import cv2
    from threadpoolctl import threadpool_limits

    cv2.setNumThreads(1)
    threadpool_limits(1)
    if initializer is not None:
        initializer(*initargs)


@contextlib.contextmanager
def pool(workers: int, initializer: Callable | None = None, initargs: tuple = ()):
    """A pool of `workers` single-threaded processes; `initializer(*initargs)` runs once in each."""
    ctx = mp.get_context("forkserver")
    with ctx.Pool(workers, initializer=_child_init, initargs=(initializer, initargs)) as p:
        yield p
