#!/usr/bin/env python3
"""
Tracker accuracy on synthetic and simulated sequences.

A thin entry point: ``needle_evaluation.eval_tracker`` (installed as ``needle_eval_tracker``).
"""

import sys

from needle_evaluation.eval_tracker import main

if __name__ == '__main__':
    sys.exit(main())
