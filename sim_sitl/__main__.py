"""``python -m sim_sitl`` == ``uavbridge sitl``."""

import sys

from uavbridge.cli import main

if __name__ == "__main__":
    sys.exit(main(["sitl", *sys.argv[1:]]))
