#!/usr/bin/env python3
"""
Echo, list and hz of live topics.

A thin entry point: ``needle_tools.echo`` (installed as ``needle_echo``).
"""

import sys

from needle_tools.echo import main

if __name__ == '__main__':
    sys.exit(main())
