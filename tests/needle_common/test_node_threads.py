"""Tier A: every node process runs OpenCV's kernels on one thread (needle_common.node)."""

import os
import subprocess
import sys

import cv2
import pytest

from needle_common.node import single_threaded_kernels

pytestmark = pytest.mark.core


def test_an_imported_opencv_is_set_to_one_thread(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv('OPENCV_FOR_THREADS_NUM', raising=False)
    old = cv2.getNumThreads()
    try:
        cv2.setNumThreads(2)
        single_threaded_kernels()
        assert cv2.getNumThreads() == 1
    finally:
        cv2.setNumThreads(old)


def test_an_opencv_not_imported_yet_is_told_by_the_environment(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv('OPENCV_FOR_THREADS_NUM', raising=False)
    monkeypatch.delitem(sys.modules, 'cv2')
    single_threaded_kernels()
    assert os.environ['OPENCV_FOR_THREADS_NUM'] == '1'
    assert 'cv2' not in sys.modules  # nothing imported for a node that does not use it
    # and OpenCV honours it when it loads
    out = subprocess.run([sys.executable, '-c', 'import cv2; print(cv2.getNumThreads())'],
                         env=dict(os.environ), capture_output=True, text=True, check=True)
    assert out.stdout.strip() == '1'


def test_a_users_setting_is_kept(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv('OPENCV_FOR_THREADS_NUM', '2')
    old = cv2.getNumThreads()
    try:
        cv2.setNumThreads(2)
        single_threaded_kernels()
        assert cv2.getNumThreads() == 2
        assert os.environ['OPENCV_FOR_THREADS_NUM'] == '2'
    finally:
        cv2.setNumThreads(old)


SIGNAL_CHILD = """
import os, signal
import rclpy
from needle_common.node import end_signal_thread
rclpy.init()
tasks = len(os.listdir('/proc/self/task'))  # OS threads, rclpy's signal thread among them
end_signal_thread()
joined = tasks - len(os.listdir('/proc/self/task'))
status = open('/proc/self/status').read().split('\\n')
mask = int(next(ln for ln in status if ln.startswith('SigIgn')).split()[1], 16)
print('ignored', *[bool(mask >> (s - 1) & 1) for s in (signal.SIGINT, signal.SIGTERM)])
os.kill(os.getpid(), signal.SIGTERM)  # discarded at once when ignored; fatal or rclpy's if not
print('joined', joined, 'ok', rclpy.ok())
rclpy.try_shutdown()
"""


def test_the_stop_joins_rclpys_signal_thread_and_ignores_further_signals() -> None:
    # run_node's stop: rclpy's signal thread must be gone before any executor or node is
    # destroyed (its unlocked walk of the SIGINT guard conditions met freed ones: SIGSEGV,
    # docs/faults.md), and a second SIGTERM must neither kill the process nor wake that thread
    out = subprocess.run([sys.executable, '-c', SIGNAL_CHILD], capture_output=True, text=True,
                         timeout=60, env=dict(os.environ))
    assert out.returncode == 0, out.stdout + out.stderr
    lines = out.stdout.split('\n')
    assert lines[0] == 'ignored True True', out.stdout
    # one OS thread fewer: rclpy's signal thread was joined; the context is still up (the
    # SIGTERM ran no handler of rclpy's, which would shut it down)
    assert lines[1] == 'joined 1 ok True', out.stdout
