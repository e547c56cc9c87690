#!/usr/bin/env python3
"""
Whether this install's Fast DDS can deadlock as a process leaves the domain (needle_common.leave).

When the last node of a process is destroyed, rmw_fastrtps calls
``DomainParticipant::set_listener(nullptr)``, which waits for running discovery callbacks with
``condition_variable::wait_until(lock, steady_clock::time_point::max(), pred)``.  Built against a
glibc without ``pthread_cond_clockwait`` (the manylinux wheels), libstdc++ converts that deadline
to the system clock; the sum overflows, and glibc answers the negative time with ``EINVAL``
without releasing the mutex, so the wait spins holding the lock a running callback needs.

This prints the two facts that decide it on this machine: whether libfastrtps imports
``pthread_cond_clockwait`` (then the steady-clock wait is direct and sound), and what this
glibc does with the deadline libstdc++ computes otherwise (the mutex still held after the call
is the deadlock).  Exit code 0 either way; it is a diagnosis, docs/faults.md says what it means.

Usage: python scripts/check_fastdds_teardown.py [--lib PATH]
"""

import argparse
import ctypes
import glob
import os
from pathlib import Path
import sys
import threading
import time
from typing import Optional


def find_fastrtps() -> Optional[Path]:
    """The libfastrtps shared library rclpy loads here (the venv or an ament prefix)."""
    prefixes = [sys.prefix] + [p for p in os.environ.get('AMENT_PREFIX_PATH', '').split(':') if p]
    for prefix in prefixes:
        found = sorted(glob.glob(os.path.join(prefix, 'lib', 'libfastrtps.so*')))
        if found:
            return Path(found[-1]).resolve()
    for d in os.environ.get('LD_LIBRARY_PATH', '').split(':'):
        found = sorted(glob.glob(os.path.join(d, 'libfastrtps.so*'))) if d else []
        if found:
            return Path(found[-1]).resolve()
    return None


def imports_clockwait(lib: Path) -> bool:
    """True when the library's dynamic string table names ``pthread_cond_clockwait``."""
    return b'pthread_cond_clockwait' in lib.read_bytes()


def glibc_answer() -> tuple[int, int, int, int]:
    """
    (tv_sec, tv_nsec, pthread_cond_timedwait's return, another thread's trylock's return).

    The deadline is libstdc++'s fallback for ``steady_clock::time_point::max()``: the system
    clock's now plus (max - the steady clock's now), wrapped to 64 bits.
    """
    libc = ctypes.CDLL('libc.so.6', use_errno=True)
    mutex = ctypes.create_string_buffer(64)
    cond = ctypes.create_string_buffer(64)
    libc.pthread_mutex_init(mutex, None)
    libc.pthread_cond_init(cond, None)

    class Timespec(ctypes.Structure):
        _fields_ = [('tv_sec', ctypes.c_long), ('tv_nsec', ctypes.c_long)]

    top = 2 ** 63 - 1
    total = (time.time_ns() + (top - time.monotonic_ns()) + 2 ** 63) % 2 ** 64 - 2 ** 63
    sec = int(total / 10 ** 9)  # C++ truncates toward zero: a negative remainder
    nsec = total - sec * 10 ** 9
    libc.pthread_mutex_lock(mutex)
    rc = libc.pthread_cond_timedwait(cond, mutex, ctypes.byref(Timespec(sec, nsec)))
    other = []
    t = threading.Thread(target=lambda: other.append(libc.pthread_mutex_trylock(mutex)))
    t.start()
    t.join()
    return sec, nsec, rc, other[0]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--lib', type=Path, help='libfastrtps to inspect (default: the one found)')
    args = ap.parse_args()
    lib = args.lib or find_fastrtps()
    if lib is None or not lib.exists():
        print('libfastrtps not found (set AMENT_PREFIX_PATH, or --lib PATH)')
        return 0
    direct = imports_clockwait(lib)
    print(f'{lib}: imports pthread_cond_clockwait: {"yes" if direct else "no"}')
    sec, nsec, rc, other = glibc_answer()
    held = other != 0
    print(f"libstdc++'s system-clock deadline for steady_clock max: tv_sec {sec}, tv_nsec {nsec}")
    print(f'glibc pthread_cond_timedwait on it: {rc} ({os.strerror(rc) if rc else "ok"}); '
          f'mutex {"still held by the waiter" if held else "released"} after the call')
    if direct:
        print('verdict: the teardown wait is a real wait on the steady clock: no spin')
    elif held:
        print('verdict: set_listener(nullptr) spins holding its mutex while a discovery callback '
              'runs: a process can hang when it leaves the domain (needle_common.leave '
              'serialises departures)')
    else:
        print('verdict: the fallback busy-waits but releases the mutex: slow, not a deadlock')
    return 0


if __name__ == '__main__':
    sys.exit(main())
