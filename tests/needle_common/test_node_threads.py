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
