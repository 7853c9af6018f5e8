import os

from nqr_train import parallel


def _parent_pid(_):
    return os.getppid()


def _threads(_):
    import cv2

    return cv2.getNumThreads()


def test_workers_are_not_forks_of_the_caller():
    # A fork of a process holding ONNX Runtime or OpenCV threads can hang on their locks.
    with parallel.pool(2) as p:
        parents = set(p.map(_parent_pid, range(4)))
    assert os.getpid() not in parents


def test_workers_run_opencv_on_one_thread():
    with parallel.pool(2) as p:
        assert set(p.map(_threads, range(4))) == {1}
