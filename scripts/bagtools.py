#!/usr/bin/env python3
"""
Record, inspect and recover bags.

A thin entry point: ``needle_tools.bag_cli`` (installed as ``needle_bag``).
"""

import sys

from needle_tools.bag_cli import main

if __name__ == '__main__':
    sys.exit(main())
