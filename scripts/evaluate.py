#!/usr/bin/env python3
"""
Seeded closed-loop evaluation, Table 3 columns.

A thin entry point: ``needle_evaluation.evaluate`` (installed as ``needle_evaluate``).
"""

import sys

from needle_evaluation.evaluate import main

if __name__ == '__main__':
    sys.exit(main())
