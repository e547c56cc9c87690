#!/usr/bin/env python3
"""
Launch the graph, recorded to an MCAP bag.

A thin entry point: ``needle_bringup.launcher`` (installed as ``needle_launch``).
"""

import sys

from needle_bringup.launcher import main

if __name__ == '__main__':
    sys.exit(main())
