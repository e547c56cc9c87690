#!/usr/bin/env python3
"""
Fit the mechanics model to recorded insertions and write a params file.

A thin entry point: ``needle_tools.calibrate`` (installed as ``needle_calibrate``).
"""

import sys

from needle_tools.calibrate import main

if __name__ == '__main__':
    sys.exit(main())
