#!/usr/bin/env python3
"""
The 32-run regression dump (exact; compare two outputs to check a refactoring).

A thin entry point: ``needle_evaluation.dump`` (installed as ``needle_dump_runs``).
"""

import sys

from needle_evaluation.dump import main

if __name__ == '__main__':
    sys.exit(main())
