#!/usr/bin/env python3
"""
The pub, param, node list, topic info and bw verbs on the live graph.

A thin entry point: ``needle_tools.ros_cli`` (installed as ``needle_ros``).
"""

import sys

from needle_tools.ros_cli import main

if __name__ == '__main__':
    sys.exit(main())
