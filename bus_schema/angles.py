"""The one angle wrap the simulator and every service use: an angle [rad] into [-pi, pi).

bus_schema is the only package the simulator and the services share, so the wrap lives here. The
convention and the arithmetic, `(a + pi) mod 2 pi - pi`, are those the simulator's kinematics and
the navigation stack always used; their results depend on its rounding (the exact
`math.remainder` form changes a lock-step mission's truth.jsonl), so it is kept bit for bit.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

TWO_PI = 2.0 * math.pi


def wrap(angle: float) -> float:
    """`angle` [rad] wrapped into [-pi, pi) (pi itself maps to -pi)."""
    return (angle + math.pi) % TWO_PI - math.pi


def wrap_array(angles: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """`wrap` element by element: `angles` [rad] into [-pi, pi). numpy's remainder rounds as
    Python's `%` does, so each element equals `wrap` of it bit for bit."""
    return np.asarray(np.remainder(angles + math.pi, TWO_PI) - math.pi, dtype=np.float64)
