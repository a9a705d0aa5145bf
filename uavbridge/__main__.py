"""``python -m uavbridge`` == ``uavbridge``."""

import sys

from uavbridge.cli import main

sys.exit(main())
