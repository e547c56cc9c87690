#!/usr/bin/env python3
"""
Figures and report of a recorded run.

A thin entry point: ``needle_bringup.report`` (installed as ``needle_report``).
"""

import sys

from needle_bringup.report import main

if __name__ == '__main__':
    sys.exit(main())
