#!/usr/bin/env python3
"""
Figures and report of a recorded run.

A thin entry point: ``needle_tools.report`` (installed as ``needle_report``).
"""

import sys

from needle_tools.report import main

if __name__ == '__main__':
    sys.exit(main())
