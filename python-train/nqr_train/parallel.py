"""Worker pools that use one thread per process.

OpenCV's and BLAS's own thread pools oversubscribe the cores when several worker
processes each start them (measured: PyTorch training beside them ran 3-10x
slower). OpenCV's count must be set in the parent *before* forking: calling
`cv2.setNumThreads` in a forked child whose parent had already used OpenCV's pool
hangs the child forever. Likewise, do not fork from a process that holds ONNX
Runtime sessions: a child forked while one of their threads holds a lock hangs
(seen in the test suite); generate farms with `workers=1` there.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp

import cv2


def _child_init() -> None:
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)


@contextlib.contextmanager
def pool(workers: int):
    """A fork pool of `workers` single-threaded processes; the parent's OpenCV threads are restored after."""
    n = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        with mp.get_context("fork").Pool(workers, initializer=_child_init) as p:
            yield p
    finally:
        cv2.setNumThreads(n)
