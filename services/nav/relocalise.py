"""Global relocalisation: a particle filter over the known map (AMCL's global localisation), for a
robot that does not know where it is (kidnapped, or a start pose nobody gave).

Particles are spread uniformly over the map's free space (or around a given pose), weighted by the
likelihood field of `services.nav.localiser` with a subsample of each scan's returns (a Gaussian
hit model mixed with a uniform share for returns from unmapped things, such as other robots),
resampled (systematic) and moved by the odometry between scans with motion noise. The hit model
starts wide and narrows with every update (annealing), so that the first, sparse spread keeps
every plausible place until the cloud has gathered. The filter reports convergence once one
cluster holds the cloud; the caller hands its estimate to the `Localiser` as the new map -> odom,
whose scan registration then refines it. The arena has no exact symmetry (the home wall sits
further from the centre than the far wall, and the four obstacles differ), but places that look
alike within the lidar's range keep two clusters alive: the filter does not converge until motion
has told them apart. Every update is vectorised over particles x returns (the first, with
`initial_particles`, is the dearest; `tests/test_relocalise.py` prints the time it took).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from bus_schema.angles import wrap_array
from bus_schema.world import OccupancyGrid
from services.nav.geometry import Pose2, between
from services.nav.localiser import LikelihoodField

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True)
class RelocaliserParams:
    # 50000 and anneal 0.8: 0 of 144 global starts (12 poses x 12 seeds, standing robots) ended in a
    # wrong place; 20000 and 0.6 put 4 of 48 in a look-alike place (home at -3.5 seen as the far wall's
    # 2.5, facing back) before motion could tell. The first update then costs ~0.5 s, once per loss.
    initial_particles: int = 50000  # spread over the free space at the start
    particles: int = 2000  # kept after the first resampling
    beams: int = 60  # returns of each scan used (evenly spaced)
    hit_sigma: float = 0.05  # the hit model's std once annealed [m]
    initial_hit_sigma: float = 0.4  # the hit model's std at the first update [m]
    anneal: float = 0.8  # the hit std shrinks by this factor per update down to hit_sigma
    random_share: float = 0.1  # a return's likelihood floor (unmapped things) relative to a hit
    effective_beams: float = 20.0  # returns are correlated: the scan counts as this many independent ones
    clearance: float = 0.1  # particles nearer an obstacle's boundary than this are impossible [m]
    trans_noise: float = 0.1  # motion noise [m per m]
    rot_noise: float = 0.1  # [rad per rad]
    roughen_xy: float = 0.02  # jitter after resampling, against particle depletion [m]
    roughen_yaw: float = 0.02  # [rad]
    converged_xy: float = 0.08  # the cloud's xy std below which it has converged [m]
    converged_yaw: float = 0.06  # [rad]
    min_updates: int = 5  # updates before convergence counts (the hit model has annealed to ~hit_sigma)


@dataclass(frozen=True)
class Estimate:
    pose: Pose2  # the weighted mean [m, m, rad]
    sigma: tuple[float, float, float]  # the cloud's std [m, m, rad]
    converged: bool


class Relocaliser:
    """A particle filter for one robot. `update` with every scan (robot-frame returns) and the odometry
    pose it was taken at; read `estimate()`."""

    def __init__(self, field: LikelihoodField, params: RelocaliserParams | None = None, seed: int = 0) -> None:
        self.params = params or RelocaliserParams()
        self.field = field
        self.rng = np.random.default_rng(seed)
        self._free_clearance = self.params.clearance
        self._free = self._free_cells()
        self.particles: F64 = np.zeros((0, 3))
        self.weights: F64 = np.zeros(0)
        self._odom: Pose2 | None = None
        self.updates = 0

    @classmethod
    def for_grid(cls, grid: OccupancyGrid, params: RelocaliserParams | None = None, seed: int = 0) -> Relocaliser:
        return cls(LikelihoodField(grid), params, seed)

    def _free_cells(self) -> npt.NDArray[np.intp]:
        rows, cols = np.nonzero(self.field.field > self.params.clearance)
        return np.asarray(np.stack([rows, cols], -1), dtype=np.intp)

    # --- starting -------------------------------------------------------------------------

    def start_global(self) -> None:
        """Spread `initial_particles` uniformly over the free space, headings uniform."""
        if self.params.clearance != self._free_clearance:  # a live parameter change
            self._free_clearance = self.params.clearance
            self._free = self._free_cells()
        n = self.params.initial_particles
        pick = self._free[self.rng.integers(0, len(self._free), n)]
        res = self.field.resolution
        x = self.field.origin[0] + (pick[:, 1] + self.rng.random(n)) * res
        y = self.field.origin[1] + (pick[:, 0] + self.rng.random(n)) * res
        self._reset(np.stack([x, y, self.rng.uniform(-math.pi, math.pi, n)], -1))

    def start_around(self, pose: Pose2, sigma: tuple[float, float, float]) -> None:
        """Spread `particles` as a Gaussian around a map pose with std `sigma` [m, m, rad]."""
        n = self.params.particles
        p = np.asarray(pose) + self.rng.normal(size=(n, 3)) * np.asarray(sigma)
        self._reset(p)

    def _reset(self, particles: F64) -> None:
        particles[:, 2] = wrap_array(particles[:, 2])
        self.particles = particles
        self.weights = np.full(len(particles), 1.0 / len(particles))
        self._odom = None
        self.updates = 0

    @property
    def active(self) -> bool:
        return len(self.particles) > 0

    def stop(self) -> None:
        self.particles, self.weights = np.zeros((0, 3)), np.zeros(0)
        self._odom = None

    # --- one scan -------------------------------------------------------------------------

    def update(self, odom_pose: Pose2, points: F64) -> Estimate:
        """Move by the odometry since the last scan, weigh with `points` (robot-frame returns [m],
        shape (n, 2)), resample."""
        if not self.active:
            raise RuntimeError("the relocaliser has not been started")
        if self._odom is not None:
            self._move(between(self._odom, odom_pose))
        self._odom = odom_pose
        self._weigh(points)
        self.updates += 1
        self._resample()
        return self.estimate()

    def _move(self, delta: Pose2) -> None:
        p = self.params
        n = len(self.particles)
        d = math.hypot(delta[0], delta[1])
        st = p.trans_noise * d
        sr = p.rot_noise * abs(delta[2]) + 0.5 * p.rot_noise * d
        dx = delta[0] + self.rng.normal(size=n) * st
        dy = delta[1] + self.rng.normal(size=n) * st
        dth = delta[2] + self.rng.normal(size=n) * sr
        x, y, th = self.particles.T
        c, s = np.cos(th), np.sin(th)
        self.particles = np.stack([x + c * dx - s * dy, y + s * dx + c * dy, wrap_array(th + dth)], -1)

    def _weigh(self, points: F64) -> None:
        p = self.params
        if len(points) > p.beams:
            points = points[np.linspace(0, len(points) - 1, p.beams).astype(np.intp)]
        if len(points) == 0:
            return
        x, y, th = self.particles.T
        c, s = np.cos(th)[:, None], np.sin(th)[:, None]
        wx = x[:, None] + c * points[:, 0] - s * points[:, 1]
        wy = y[:, None] + s * points[:, 0] + c * points[:, 1]
        d = self._distance(wx.ravel(), wy.ravel()).reshape(wx.shape)
        sigma = max(p.hit_sigma, p.initial_hit_sigma * p.anneal**self.updates)
        per_beam = np.log(np.exp(-0.5 * (d / sigma) ** 2) + p.random_share)
        ll = per_beam.sum(axis=1) * min(1.0, p.effective_beams / len(points))
        ll[self._distance(x, y) < p.clearance] = -np.inf  # inside an obstacle, or off the map
        ll += np.log(np.maximum(self.weights, 1e-300))
        top = float(ll.max())
        if not math.isfinite(top):  # every particle impossible: start over
            self.start_global()
            return
        w = np.exp(ll - top)
        self.weights = w / w.sum()

    def _distance(self, x: F64, y: F64) -> F64:
        """|distance| [m] to the nearest boundary at map points, from the nearest cell (AMCL's
        lookup); points off the map are far from everything."""
        f = self.field
        col = np.floor((x - f.origin[0]) / f.resolution).astype(np.intp)
        row = np.floor((y - f.origin[1]) / f.resolution).astype(np.intp)
        on = (col >= 0) & (row >= 0) & (col < f.width) & (row < f.height)
        d = np.abs(f.field[np.clip(row, 0, f.height - 1), np.clip(col, 0, f.width - 1)])
        return np.asarray(np.where(on, d, 10.0), dtype=np.float64)

    def _resample(self) -> None:
        """Systematic resampling down to `particles`, with a little jitter."""
        p = self.params
        n = min(p.particles, len(self.particles))
        positions = (self.rng.random() + np.arange(n)) / n
        idx = np.minimum(np.searchsorted(np.cumsum(self.weights), positions), len(self.weights) - 1)
        chosen = self.particles[idx].copy()
        chosen[:, :2] += self.rng.normal(size=(n, 2)) * p.roughen_xy
        chosen[:, 2] = wrap_array(chosen[:, 2] + self.rng.normal(size=n) * p.roughen_yaw)
        self.particles = chosen
        self.weights = np.full(n, 1.0 / n)

    # --- the answer -----------------------------------------------------------------------

    def estimate(self) -> Estimate:
        """The weighted mean and std of the cloud; converged once it is one tight cluster."""
        p = self.params
        w = self.weights
        x, y, th = self.particles.T
        mx, my = float(w @ x), float(w @ y)
        cs, sn = float(w @ np.cos(th)), float(w @ np.sin(th))
        mth = math.atan2(sn, cs)
        sx = math.sqrt(max(float(w @ (x - mx) ** 2), 0.0))
        sy = math.sqrt(max(float(w @ (y - my) ** 2), 0.0))
        sth = math.sqrt(max(float(w @ wrap_array(th - mth) ** 2), 0.0))
        converged = self.updates >= p.min_updates and max(sx, sy) < p.converged_xy and sth < p.converged_yaw
        return Estimate((mx, my, mth), (sx, sy, sth), converged)
