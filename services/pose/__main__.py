"""`python -m services.pose --robot robotN --robots N [--initial-pose x,y,yaw]`: publishes the map-frame pose."""

from __future__ import annotations

import sys

from services.pose.service import main

if __name__ == "__main__":
    sys.exit(main())
