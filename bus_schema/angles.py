"""The one angle wrap the simulator and every service use: an angle [rad] into [-pi, pi).

bus_schema is the only package the simulator and the services share, so the wrap lives here, and
no other module wraps an angle itself (tests/test_angles.py greps for copies). The convention is
the half-open [-pi, pi) of the simulator's kinematics and the navigation stack: pi maps to -pi,
so every heading has exactly one representation. The arithmetic, `(a + pi) mod 2 pi - pi`, is
theirs too; its results depend on its rounding (the exact `math.remainder` form changes a
lock-step mission's truth.jsonl), so it is kept, with one guard: an angle within an ulp below -pi
rounds to pi there, and comes back as -pi instead.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

TWO_PI = 2.0 * math.pi


def wrap(angle: float) -> float:
    """`angle` [rad] wrapped into [-pi, pi) (pi itself maps to -pi). NaN and +-inf give NaN."""
    out = (angle + math.pi) % TWO_PI - math.pi
    return -math.pi if out >= math.pi else out


def wrap_array(angles: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """`wrap` element by element: `angles` [rad] into [-pi, pi). numpy's remainder rounds as
    Python's `%` does, so each element equals `wrap` of it bit for bit (NaN for NaN; +-inf is
    NaN too, with numpy's invalid-value warning)."""
    out = np.remainder(angles + math.pi, TWO_PI) - math.pi
    return np.asarray(np.where(out >= math.pi, -math.pi, out), dtype=np.float64)
