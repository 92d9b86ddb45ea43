"""Map-frame localisation: odometry composed with a map -> odom correction that scan-to-map
registration keeps honest (the AMCL stand-in).

Each scan is registered against a likelihood field of the known map by robust Gauss-Newton
(a MAP estimate: the odometry prediction is the prior, with a covariance grown by the motion since
the last scan, so directions the scan cannot see, like along a bare wall, stay on odometry). The
field is the signed distance to the centres of the map's boundary cells: the map marks a cell
occupied when the surface passes within half a cell of its centre, so the centre is the unbiased
guess of where the surface is (a cell's edge would be up to a cell off). One scan costs ~1 ms.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from bus_schema import world
from bus_schema.world import FREE, OccupancyGrid
from services.nav.geometry import Pose2, between, compose, inverse, wrap

F64 = npt.NDArray[np.float64]


class LikelihoodField:
    """Signed distance [m] to the occupied boundary (positive in free space), with its gradient,
    bilinearly interpolated."""

    def __init__(self, grid: OccupancyGrid) -> None:
        occupied = np.asarray(grid.data != FREE)
        res = grid.resolution
        outside = ndimage.distance_transform_edt(~occupied) * res
        inside = ndimage.distance_transform_edt(occupied) * res
        self.field: F64 = np.asarray(np.where(occupied, -(inside - res), outside), dtype=np.float64)
        gy, gx = np.gradient(self.field, res)
        self.gx: F64 = np.asarray(gx, dtype=np.float64)
        self.gy: F64 = np.asarray(gy, dtype=np.float64)
        # The three stacked, so that one gather per corner serves all of them.
        self._stacked: F64 = np.ascontiguousarray(np.stack([self.field, self.gx, self.gy]))
        self.origin = grid.origin
        self.resolution = res
        self.height, self.width = int(occupied.shape[0]), int(occupied.shape[1])

    def sample(self, xy: F64) -> tuple[F64, F64, F64, npt.NDArray[np.bool_]]:
        """(distance, d/dx, d/dy, on_grid) at map points xy (shape (n, 2))."""
        fx = (xy[:, 0] - self.origin[0]) / self.resolution - 0.5
        fy = (xy[:, 1] - self.origin[1]) / self.resolution - 0.5
        c0, r0 = np.floor(fx).astype(np.intp), np.floor(fy).astype(np.intp)
        on = (c0 >= 0) & (r0 >= 0) & (c0 < self.width - 1) & (r0 < self.height - 1)
        c0, r0 = np.clip(c0, 0, self.width - 2), np.clip(r0, 0, self.height - 2)
        tx, ty = fx - c0, fy - r0
        w00, w01, w10, w11 = (1 - tx) * (1 - ty), tx * (1 - ty), (1 - tx) * ty, tx * ty
        # The same products and sums per value as interpolating each field alone, and each result
        # a contiguous row (the callers' dot products and means then add up in the same order).
        g = self._stacked.reshape(3, -1)
        i00 = r0 * self.width + c0
        i10 = i00 + self.width
        v = (np.take(g, i00, axis=1) * w00 + np.take(g, i00 + 1, axis=1) * w01 + np.take(g, i10, axis=1) * w10
             + np.take(g, i10 + 1, axis=1) * w11)  # fmt: skip
        return v[0], v[1], v[2], on


@dataclass(frozen=True)
class LocaliserParams:
    point_sigma: float = 0.03  # per-return measurement noise [m]
    effective_points: float = 40.0  # returns are correlated: count at most this many as independent
    huber: float = 0.05  # residual beyond which a return is down-weighted [m]
    outlier: float = 0.25  # residual beyond which a return is ignored (other robots) [m]
    min_inliers: int = 40
    min_inlier_ratio: float = 0.5
    max_rms: float = 0.06  # inlier residual RMS beyond which the match is refused [m]
    max_iterations: int = 12
    trans_noise: float = 0.05  # odometry drift [m per m]
    rot_noise: float = 0.05  # [rad per rad]
    rot_per_trans: float = 0.03  # [rad per m]
    floor_sigma: float = 0.002  # per-scan process noise floor [m, rad]
    initial_sigma: tuple[float, float, float] = (0.05, 0.05, 0.05)  # [m, m, rad]
    max_correction: float = 0.5  # a registration that moves the pose further is refused [m]
    localised_sigma: float = 0.25  # xy std beyond which the estimate is flagged not localised [m]
    point_stride: int = 1  # use every n-th return


@dataclass(frozen=True)
class MatchResult:
    accepted: bool
    pose: Pose2  # map-frame robot pose at the scan [m, m, rad]
    inliers: int
    rms: float  # of inlier residuals [m]
    sigma: tuple[float, float, float]  # posterior std [m, m, rad]
    reason: str = ""


class Localiser:
    """Tracks map <- odom. Feed it every scan with the odometry pose at the scan's stamp."""

    def __init__(self, grid: OccupancyGrid, map_from_odom: Pose2, params: LocaliserParams | None = None) -> None:
        self.params = params or LocaliserParams()
        self.field = LikelihoodField(grid)
        self.map_from_odom: Pose2 = map_from_odom
        s = self.params.initial_sigma
        self.cov: F64 = np.diag([s[0] ** 2, s[1] ** 2, s[2] ** 2])
        self._last_odom: Pose2 | None = None
        self.lidar = (world.LIDAR_POSITION[0], world.LIDAR_POSITION[1])
        self.updates = 0
        self.rejected = 0

    def reset(self, map_pose: Pose2, odom_pose: Pose2, sigma: tuple[float, float, float]) -> None:
        """Track again from `map_pose`, the robot's map pose at odom pose `odom_pose`, with std
        `sigma` [m, m, rad] (a relocalisation's result or an initial pose given at run time)."""
        self.map_from_odom = compose(map_pose, inverse(odom_pose))
        self.cov = np.diag([sigma[0] ** 2, sigma[1] ** 2, sigma[2] ** 2])
        self._last_odom = odom_pose

    def map_pose(self, odom_pose: Pose2) -> Pose2:
        """Map-frame pose of base_footprint for an odom-frame pose."""
        return compose(self.map_from_odom, odom_pose)

    @property
    def sigma(self) -> tuple[float, float, float]:
        # Scalar math (read at every odometry): the same correctly rounded square roots as numpy's.
        c = self.cov
        return (
            math.sqrt(max(float(c[0, 0]), 0.0)),
            math.sqrt(max(float(c[1, 1]), 0.0)),
            math.sqrt(max(float(c[2, 2]), 0.0)),
        )

    @property
    def localised(self) -> bool:
        c = self.cov
        return math.sqrt(max(float(c[0, 0]), float(c[1, 1]), 0.0)) < self.params.localised_sigma

    def _propagate(self, odom_pose: Pose2) -> None:
        p = self.params
        if self._last_odom is None:
            self._last_odom = odom_pose
            return
        dx, dy, dth = between(self._last_odom, odom_pose)
        self._last_odom = odom_pose
        d = math.hypot(dx, dy)
        st = p.trans_noise * d + p.floor_sigma
        sr = p.rot_noise * abs(dth) + p.rot_per_trans * d + p.floor_sigma
        # Noise enters in the robot frame at the new pose; for the isotropic xy part the frame
        # does not matter, and the heading's lever arm is what grows x/y later.
        pose = self.map_pose(odom_pose)
        prev = self.map_pose(compose(odom_pose, inverse((dx, dy, dth))))
        jac = np.array([[1.0, 0.0, -(pose[1] - prev[1])], [0.0, 1.0, pose[0] - prev[0]], [0.0, 0.0, 1.0]])
        self.cov = jac @ self.cov @ jac.T + np.diag([st**2, st**2, sr**2])

    def scan_points(self, ranges: F64, angles: F64, range_min: float, range_max: float) -> F64:
        """Returns in the robot frame [m] (shape (n, 2)); NaN ranges and out-of-range ones dropped."""
        ok = np.isfinite(ranges) & (ranges >= range_min) & (ranges < range_max - 1e-6)
        if self.params.point_stride > 1:
            stride = np.zeros_like(ok)
            stride[:: self.params.point_stride] = True
            ok &= stride
        r, a = ranges[ok], angles[ok]
        return np.stack([self.lidar[0] + r * np.cos(a), self.lidar[1] + r * np.sin(a)], -1)

    def register(self, prior: Pose2, prior_cov: F64, points: F64) -> tuple[MatchResult, F64]:
        """MAP registration of robot-frame `points` starting at `prior`; returns the result and
        the posterior covariance (the prior's when refused)."""
        p = self.params
        x = np.array(prior, dtype=np.float64)
        info_prior = np.linalg.inv(prior_cov)
        inv_var = 1.0 / p.point_sigma**2
        h = np.zeros((3, 3))
        inliers = 0
        rms = math.inf
        for _ in range(p.max_iterations):
            c, s = math.cos(x[2]), math.sin(x[2])
            rx = c * points[:, 0] - s * points[:, 1]
            ry = s * points[:, 0] + c * points[:, 1]
            world_pts = np.stack([x[0] + rx, x[1] + ry], -1)
            e, gx, gy, on = self.field.sample(world_pts)
            ae = np.abs(e)
            inlier = on & (ae < p.outlier)
            w = np.where(inlier, np.where(ae < p.huber, 1.0, p.huber / np.maximum(ae, 1e-12)), 0.0)
            inliers = int(inlier.sum())
            if inliers < p.min_inliers:
                refused = MatchResult(False, prior, inliers, math.inf, self._sig(prior_cov), "too few returns match the map")
                return refused, prior_cov
            scale = min(1.0, p.effective_points / inliers) * inv_var
            jac = np.stack([gx, gy, -gx * ry + gy * rx], -1)
            jw = jac * (w * scale)[:, None]
            h = jw.T @ jac + info_prior
            dx = x - np.asarray(prior)
            dx[2] = wrap(float(dx[2]))
            g = jw.T @ e + info_prior @ dx
            step = -np.linalg.solve(h, g)
            x = x + step
            rms = float(np.sqrt(np.mean(e[inlier] ** 2)))
            if abs(step[0]) < 1e-5 and abs(step[1]) < 1e-5 and abs(step[2]) < 1e-5:
                break
        pose = (float(x[0]), float(x[1]), wrap(float(x[2])))
        cov: F64 = np.asarray(np.linalg.inv(h), dtype=np.float64)
        n_valid = len(points)
        if n_valid and inliers < p.min_inlier_ratio * n_valid:
            return MatchResult(False, prior, inliers, rms, self._sig(prior_cov), "most returns do not match the map"), prior_cov
        if rms > p.max_rms:
            return MatchResult(False, prior, inliers, rms, self._sig(prior_cov), "returns fit the map poorly"), prior_cov
        if math.hypot(pose[0] - prior[0], pose[1] - prior[1]) > p.max_correction:
            return MatchResult(False, prior, inliers, rms, self._sig(prior_cov), "correction too large"), prior_cov
        return MatchResult(True, pose, inliers, rms, self._sig(cov)), cov

    @staticmethod
    def _sig(cov: F64) -> tuple[float, float, float]:
        d = np.sqrt(np.maximum(np.diag(cov), 0.0))
        return float(d[0]), float(d[1]), float(d[2])

    def update(self, odom_pose: Pose2, ranges: F64, angles: F64, range_min: float, range_max: float) -> MatchResult:
        """Register a scan taken at odom-frame pose `odom_pose`; moves map <- odom on success."""
        self._propagate(odom_pose)
        prior = self.map_pose(odom_pose)
        points = self.scan_points(ranges, angles, range_min, range_max)
        if len(points) < self.params.min_inliers:
            self.rejected += 1
            return MatchResult(False, prior, len(points), math.inf, self.sigma, "too few returns")
        result, cov = self.register(prior, self.cov, points)
        if result.accepted:
            self.cov = cov
            self.map_from_odom = compose(result.pose, inverse(odom_pose))
            self.updates += 1
        else:
            self.rejected += 1
        return result
