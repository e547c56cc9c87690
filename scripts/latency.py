#!/usr/bin/env python3
"""
Latency figures of a recorded run.

A thin entry point: ``needle_tools.latency`` (installed as ``needle_latency``).
"""

import sys

from needle_tools.latency import main

if __name__ == '__main__':
    sys.exit(main())
