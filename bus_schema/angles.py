"""The one angle wrap the simulator and every service use: an angle [rad] into [-pi, pi).

bus_schema is the only package the simulator and the services share, so the wrap lives here. The
convention and the arithmetic, `(a + pi) mod 2 pi - pi`, are those the simulator's kinematics and
the navigation stack always used; their results depend on its rounding (the exact
`math.remainder` form changes a lock-step mission's truth.jsonl), so it is kept bit for bit.
"""

from __future__ import annotations

import math

TWO_PI = 2.0 * math.pi


def wrap(angle: float) -> float:
    """`angle` [rad] wrapped into [-pi, pi) (pi itself maps to -pi)."""
    return (angle + math.pi) % TWO_PI - math.pi
