"""`python -m simulator`."""

import sys

from simulator.service import main

sys.exit(main())
