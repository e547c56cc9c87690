#!/usr/bin/env python3
"""
Latency figures of a recorded run.

A thin entry point: ``needle_bringup.latency`` (installed as ``needle_latency``).
"""

import sys

from needle_bringup.latency import main

if __name__ == '__main__':
    sys.exit(main())
