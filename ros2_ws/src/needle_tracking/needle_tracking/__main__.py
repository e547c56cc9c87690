"""Entry point: ``python -m needle_tracking track BAG --topic /us/image --roi U V``."""

import sys

from needle_tracking.cli import main

if __name__ == '__main__':
    sys.exit(main())
