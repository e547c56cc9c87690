#!/usr/bin/env python3
"""
Long soak run of the graph.

A thin entry point: ``needle_bringup.soak`` (installed as ``needle_soak``).
"""

import sys

from needle_bringup.soak import main

if __name__ == '__main__':
    sys.exit(main())
