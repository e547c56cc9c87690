#!/usr/bin/env python3
"""
Replay a bag into the graph.

A thin entry point: ``needle_tools.replay`` (installed as ``needle_replay``).
"""

import sys

from needle_tools.replay import main

if __name__ == '__main__':
    sys.exit(main())
