#!/usr/bin/env python3
"""
Regenerate the declared-parameter table and docs/parameters.md from the nodes' descriptors.

A thin entry point: ``needle_bringup.param_table`` (``--check`` exits 1 when either is stale).
"""

import sys

from needle_bringup.param_table import gen_main

if __name__ == '__main__':
    sys.exit(gen_main())
