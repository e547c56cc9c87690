#!/usr/bin/env python3
"""
Run the calibration protocol in process and write one bag per insertion.

A thin entry point: ``needle_evaluation.calibration`` (installed as ``needle_calibration_run``).
"""

import sys

from needle_evaluation.calibration import main

if __name__ == '__main__':
    sys.exit(main())
