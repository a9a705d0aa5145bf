import sys

from uavbridge.cli import main

sys.exit(main())
