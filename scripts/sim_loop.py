#!/usr/bin/env python3
"""
One in-process closed-loop insertion.

A thin entry point: ``needle_evaluation.harness`` (installed as ``needle_sim_loop``).
"""

import sys

from needle_evaluation.harness import main

if __name__ == '__main__':
    sys.exit(main())
