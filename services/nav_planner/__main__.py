"""`python -m services.nav_planner --robot robotN --robots N [--no-obstacles]`: NavigateToPose for one robot."""

from __future__ import annotations

import sys

from services.nav_planner.service import main

if __name__ == "__main__":
    sys.exit(main())
