"""The shared world model as a pure module: item tracks fused from every robot's detections,
item events from item_holders, the claims arbiter, and a camera coverage grid.

Tracks: each detection becomes a map-frame measurement with an anisotropic covariance (range
error grows with distance squared, bearing error is small; see `camera`), matched per colour to
the track with the smallest Mahalanobis distance inside a gate and fused by the information
filter, so views from different robots triangulate an item far better than one range estimate.
A track in a camera's reliable view (in range, inside the frustum, unoccluded by the map, other
robots or nearer items, and not overlapping another item of its colour in the image, which the
detector may merge into a dropped concave blob) that is not detected gathers misses and is
removed after a few; a fresh detection clears them.

Events: item_holders transitions are exact, so they act at once: a pickup removes the nearest
track of the picked colour at the robot, a swap removes the picked one and adds the dropped one
where it was, and a delivery predicts the item's respawn in its cluster (a `predicted` track
centred on the cluster, confirmed by the first detection of that colour nearby). Cluster
membership travels with swaps (the rule exchanges it), which is what makes a deliberate upgrade
pay twice: the upgraded item later respawns in the cluster the cheap item came from.

Claims: robots publish the track ids they want and those they hold; an id is granted to one
robot at a time and is never granted to another while any robot still lists it as claimed, so
published claims never overlap (a lock server, not a vote).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from bus_schema import world
from bus_schema.angles import wrap
from bus_schema.messages import ITEM_VALUES, Colour, Item
from services.mapping import camera
from services.mapping.camera import Measurement, Occlusion

F64 = npt.NDArray[np.float64]

MEMBER_RADIUS = 0.55  # an item lies within 0.5 m of its cluster centre; plus the estimate error [m]


def nearest_centre(colour: Colour | None, x: float, y: float) -> tuple[float, float]:
    """The valid cluster centre nearest (x, y) [m] for an item seeded with `colour` (any colour's
    range when None)."""
    ranges = world.CLUSTER_CENTRE_X.values() if colour is None else [world.CLUSTER_CENTRE_X[colour]]
    xs = range(min(low for low, _ in ranges), max(high for _, high in ranges) + 1)
    best, best_d = (0.0, 0.0), math.inf
    for cx in xs:
        for cy in range(world.CLUSTER_CENTRE_Y[0], world.CLUSTER_CENTRE_Y[1] + 1):
            if (cx, cy) in world.CLUSTER_OBSTACLE_CELLS:
                continue
            d = math.hypot(x - cx, y - cy)
            if d < best_d:
                best, best_d = (float(cx), float(cy)), d
    return best


def membership_centre(colour: Colour, x: float, y: float) -> tuple[float, float]:
    """The centre of the cluster a free item of `colour` at (x, y) [m] belongs to. Every free item
    lies within 0.5 m of its cluster's centre (placement, respawn, and a swap, which drops the
    held item where the picked one lay and gives it the picked one's cluster), and centres are
    1 m apart on the grid: the colour's own nearest centre when it is that close, else the
    nearest centre of any colour (the item came in by a swap, or respawned there since)."""
    own = nearest_centre(colour, x, y)
    if math.hypot(own[0] - x, own[1] - y) <= MEMBER_RADIUS:
        return own
    return nearest_centre(None, x, y)


def fuse_estimates(mean: F64, cov: F64, other_mean: F64, other_cov: F64) -> tuple[F64, F64]:
    """The information filter's update: two independent Gaussian estimates (mean [m], 2 x 2
    covariance [m^2]) of one point fused into one, as (mean, covariance)."""
    info = np.linalg.inv(cov)
    info_other = np.linalg.inv(other_cov)
    fused_cov: F64 = np.linalg.inv(info + info_other)
    return fused_cov @ (info @ mean + info_other @ other_mean), fused_cov


@dataclass(frozen=True)
class FusionParams:
    """gate: chi-square gate (2 dof, 99.9 %); max_gate: Euclidean cap on a match [m] (items of one
    cluster are >= 0.3 m apart); misses_to_remove: reliable views without a detection before a
    track is dropped; ghost_misses: full views of a predicted respawn's disc without a detection
    before it is dropped; ghost_sigma: spread of a predicted respawn [m]; ghost_gate: how far from
    its cluster centre a detection confirms it [m]; process_noise: position variance growth [m^2/s]
    (keeps old estimates open to correction); merge_distance: same-colour tracks closer than this
    are one item [m]; event_radius: how far from the robot an event's track may be [m];
    prefer_bonus: head start of the robot's claimed track in matching an event [m]; sigma_floor:
    smallest published sigma [m]; claim_stale: a robot silent this long loses its grants [s];
    miss_range: farthest camera distance at which a missed detection counts [m]."""

    gate: float = 13.8
    max_gate: float = 0.28
    misses_to_remove: int = 3
    ghost_misses: int = 8
    ghost_sigma: float = 0.3
    ghost_gate: float = 0.75
    process_noise: float = 1e-5
    merge_distance: float = 0.12
    event_radius: float = 0.45
    prefer_bonus: float = 0.1
    sigma_floor: float = 0.01
    claim_stale: float = 10.0
    miss_range: float = 2.6  # beyond this camera distance [m] a missing detection proves nothing (limit ~3.4 m)


@dataclass
class Track:
    track_id: int
    colour: Colour
    mean: F64  # map-frame (x, y) [m]
    cov: F64  # 2 x 2 [m^2]
    observations: int
    last_seen: float  # [s]
    updated: float  # [s], for process noise
    cluster: tuple[float, float]
    membership_known: bool = False  # cluster came from an event rather than from the position
    predicted: bool = False
    misses: int = 0

    @property
    def value(self) -> int:
        return ITEM_VALUES[self.colour]

    @property
    def x(self) -> float:
        return float(self.mean[0])

    @property
    def y(self) -> float:
        return float(self.mean[1])

    @property
    def sigma(self) -> float:
        return float(math.sqrt(max(np.linalg.eigvalsh(self.cov)[-1], 0.0)))


@dataclass
class RobotClaims:
    stamp: float
    want: tuple[int, ...] = ()
    claimed: tuple[int, ...] = ()


@dataclass
class Coverage:
    """Sim time [s] at which each 0.25 m cell of the arena interior was last seen."""

    resolution: float = 0.25
    origin: tuple[float, float] = (world.INTERIOR_X[0], world.INTERIOR_Y[0])
    width: int = math.ceil((world.INTERIOR_X[1] - world.INTERIOR_X[0]) / 0.25)
    height: int = math.ceil((world.INTERIOR_Y[1] - world.INTERIOR_Y[0]) / 0.25)
    last_seen: F64 = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self) -> None:
        if self.last_seen.size != self.width * self.height:
            self.last_seen = np.full(self.width * self.height, -math.inf)

    def centres(self) -> tuple[F64, F64]:
        cols, rows = np.meshgrid(np.arange(self.width), np.arange(self.height))
        xs = self.origin[0] + (cols.ravel() + 0.5) * self.resolution
        ys = self.origin[1] + (rows.ravel() + 0.5) * self.resolution
        return xs.astype(np.float64), ys.astype(np.float64)

    def ages(self, now: float, cap: int = 999) -> list[int]:
        age = np.clip(now - self.last_seen, 0.0, cap)
        return [int(a) for a in np.nan_to_num(age, nan=cap, posinf=cap)]


class WorldModel:
    """Fused item tracks, item events, claims and coverage for the whole fleet."""

    def __init__(self, params: FusionParams | None = None, *, with_obstacles: bool = True, coverage: bool = True) -> None:
        self.params = params or FusionParams()
        self.occlusion = Occlusion(with_obstacles)
        self.tracks: dict[int, Track] = {}
        self._ids = itertools.count()
        self.held_membership: dict[str, tuple[float, float] | None] = {}
        self.claims: dict[str, RobotClaims] = {}
        self.grants: dict[int, str] = {}
        self.coverage: Coverage | None = Coverage() if coverage else None
        self._cells = self.coverage.centres() if self.coverage is not None else None
        self.removed: list[tuple[int, str]] = []  # (track id, why), newest last; for logs and tests

    # --- tracks ----------------------------------------------------------------------------

    def _new_track(
        self,
        colour: Colour,
        mean: F64,
        cov: F64,
        stamp: float,
        *,
        cluster: tuple[float, float] | None = None,
        predicted: bool = False,
        observations: int = 1,
    ) -> Track:
        known = cluster is not None
        centre = cluster if cluster is not None else membership_centre(colour, float(mean[0]), float(mean[1]))
        track = Track(next(self._ids), colour, mean.copy(), cov.copy(), observations, stamp, stamp, centre, known, predicted)
        self.tracks[track.track_id] = track
        return track

    def _remove(self, track_id: int, why: str) -> Track | None:
        track = self.tracks.pop(track_id, None)
        if track is not None:
            self.grants.pop(track_id, None)
            self.removed.append((track_id, why))
            del self.removed[:-256]
        return track

    def _predict(self, track: Track, stamp: float) -> None:
        dt = max(0.0, stamp - track.updated)
        if dt > 0 and not track.predicted:
            track.cov = track.cov + np.eye(2) * self.params.process_noise * dt
        track.updated = max(track.updated, stamp)

    def _fuse(self, track: Track, m: Measurement, stamp: float) -> None:
        if track.predicted:
            track.mean = np.array([m.x, m.y])
            track.cov = m.cov.copy()
            track.predicted = False
            track.observations = 1
        else:
            track.mean, track.cov = fuse_estimates(track.mean, track.cov, np.array([m.x, m.y]), m.cov)
            track.observations += 1
        track.last_seen = stamp
        track.updated = stamp
        track.misses = 0
        if not track.membership_known:
            track.cluster = membership_centre(track.colour, track.x, track.y)

    def _mahalanobis(self, track: Track, m: Measurement) -> float:
        d = np.array([m.x, m.y]) - track.mean
        s = track.cov + m.cov
        return float(d @ np.linalg.solve(s, d))

    def observe(
        self,
        robot: str,
        stamp: float,
        pose: tuple[float, float, float],
        items: Sequence[Item],
        *,
        other_robots: Sequence[tuple[float, float]] = (),
        f: float = world.FOCAL_LENGTH,
    ) -> list[int]:
        """Fuse one camera frame of `robot` at robot pose (x, y, yaw) taken at `stamp` [s];
        returns the ids of the tracks it detected."""
        p = self.params
        measurements = [(camera.measure(pose, item, f), item.colour) for item in items]
        for track in self.tracks.values():
            self._predict(track, stamp)
        # Greedy assignment, best pairs first, among confirmed tracks of the same colour.
        pairs: list[tuple[float, int, int]] = []
        for mi, (m, colour) in enumerate(measurements):
            for track in self.tracks.values():
                if track.predicted or track.colour != colour:
                    continue
                if math.hypot(m.x - track.x, m.y - track.y) > max(p.max_gate, 0.0):
                    continue
                d2 = self._mahalanobis(track, m)
                if d2 <= p.gate:
                    pairs.append((d2, mi, track.track_id))
        pairs.sort()
        used_m: set[int] = set()
        matched: dict[int, int] = {}
        for _, mi, tid in pairs:
            if mi in used_m or tid in matched:
                continue
            used_m.add(mi)
            matched[tid] = mi
        for tid, mi in matched.items():
            self._fuse(self.tracks[tid], measurements[mi][0], stamp)
        seen = list(matched)
        # Unmatched detections confirm a predicted respawn of their colour nearby, else start a track.
        for mi, (m, colour) in enumerate(measurements):
            if mi in used_m:
                continue
            ghost = min(
                (t for t in self.tracks.values() if t.predicted and t.colour == colour
                 and math.hypot(m.x - t.x, m.y - t.y) <= p.ghost_gate),
                key=lambda t: math.hypot(m.x - t.x, m.y - t.y),
                default=None,
            )  # fmt: skip
            if ghost is not None:
                self._fuse(ghost, m, stamp)
                seen.append(ghost.track_id)
            else:
                seen.append(self._new_track(colour, np.array([m.x, m.y]), m.cov, stamp).track_id)
        self._negative(pose, stamp, set(seen), measurements, other_robots)
        self._merge()
        if self.coverage is not None:
            self._cover(pose, stamp, other_robots)
        return seen

    def _negative(
        self,
        pose: tuple[float, float, float],
        stamp: float,
        seen: set[int],
        measurements: Sequence[tuple[Measurement, Colour]],
        other_robots: Sequence[tuple[float, float]],
    ) -> None:
        """Count a miss for every track the camera should have detected and did not."""
        p = self.params
        cam = camera.camera_pose(*pose)
        candidates = [t for t in self.tracks.values() if t.track_id not in seen]
        if not candidates:
            return
        xs = np.array([t.x for t in candidates])
        ys = np.array([t.y for t in candidates])
        d = np.hypot(xs - cam[0], ys - cam[1])
        # Keep the whole disc off the image border: its angular radius plus a little.
        margin = np.arcsin(np.minimum(1.0, camera.ITEM_RADIUS / np.maximum(d, 0.1))) + 0.04
        # A predicted respawn is looked for over a band around its guess: its whole gate disc
        # off the image border, and nearer and farther limits shrunk by the gate.
        ghost_r = p.ghost_gate * 0.75
        near = np.full(len(candidates), camera.RELIABLE_RANGE[0])
        far = np.full(len(candidates), p.miss_range)
        for i, t in enumerate(candidates):
            if t.predicted:
                margin[i] = math.asin(min(1.0, ghost_r / max(d[i], ghost_r + 1e-3))) + 0.03
                near[i], far[i] = 0.3 + ghost_r, 2.6 - ghost_r
        view = camera.in_view(cam, xs, ys, margin=margin, near=near, far=far)
        if not view.any():
            return
        clear = self.occlusion.visible(cam, xs[view], ys[view], stop_short=0.1)
        detected = [(m.x, m.y, m.range) for m, _ in measurements]
        for t, ok in zip((t for t, v in zip(candidates, view, strict=True) if v), clear, strict=True):
            if not ok or camera.robot_blocks(cam[:2], t.x, t.y, list(other_robots)):
                continue
            if not t.predicted and t.sigma > 0.25:
                continue  # too uncertain to say where to look
            rng = math.hypot(t.x - cam[0], t.y - cam[1])
            bearing = math.atan2(t.y - cam[1], t.x - cam[0])
            if self._hidden_by_item(cam, t, rng, bearing, detected):
                continue
            t.misses += 1
            limit = p.ghost_misses if t.predicted else p.misses_to_remove
            if t.misses >= limit:
                self._remove(t.track_id, "not seen where expected")

    def _hidden_by_item(
        self,
        cam: tuple[float, float, float],
        track: Track,
        rng: float,
        bearing: float,
        detected: Sequence[tuple[float, float, float]],
    ) -> bool:
        """Another item overlapping it in the image may hide or spoil it: a nearer one (detected
        now, or tracked) of any colour bites into its disc or covers it, and a tracked one of its
        own colour, nearer or farther, merges with it into one blob that the detector may drop
        as concave (`simulator.detection.resolve_overlaps` is the model)."""
        width = math.asin(min(1.0, camera.ITEM_RADIUS / max(rng, 0.1)))
        others = [(x, y) for x, y, r in detected if r < rng - 0.05]
        others += [
            (t.x, t.y) for t in self.tracks.values()
            if t is not track and not t.predicted
            and (math.hypot(t.x - cam[0], t.y - cam[1]) < rng - 0.05
                 or (t.colour == track.colour and math.hypot(t.x - track.x, t.y - track.y) > 0.05))
        ]  # fmt: skip
        for x, y in others:
            r = math.hypot(x - cam[0], y - cam[1])
            b = math.atan2(y - cam[1], x - cam[0])
            gap = abs(wrap(b - bearing))
            if gap < width + math.asin(min(1.0, camera.ITEM_RADIUS / max(r, 0.1))) + 0.02:
                return True
        return False

    def _merge(self) -> None:
        """Same-colour tracks that converged onto one spot are one item: keep the older id."""
        tracks = sorted((t for t in self.tracks.values() if not t.predicted), key=lambda t: t.track_id)
        for i, a in enumerate(tracks):
            if a.track_id not in self.tracks:
                continue
            for b in tracks[i + 1 :]:
                if b.track_id not in self.tracks or b.colour != a.colour:
                    continue
                if math.hypot(a.x - b.x, a.y - b.y) < self.params.merge_distance:
                    a.mean, a.cov = fuse_estimates(a.mean, a.cov, b.mean, b.cov)
                    a.observations += b.observations
                    a.last_seen = max(a.last_seen, b.last_seen)
                    if b.track_id in self.grants and a.track_id not in self.grants:
                        self.grants[a.track_id] = self.grants[b.track_id]
                    self._remove(b.track_id, f"merged into {a.track_id}")

    def _cover(self, pose: tuple[float, float, float], stamp: float, other_robots: Sequence[tuple[float, float]]) -> None:
        assert self.coverage is not None and self._cells is not None
        cam = camera.camera_pose(*pose)
        xs, ys = self._cells
        view = camera.in_view(cam, xs, ys, margin=0.05, near=0.0, far=camera.RELIABLE_RANGE[1])
        idx = np.flatnonzero(view)
        if len(idx) == 0:
            return
        clear = self.occlusion.visible(cam, xs[idx], ys[idx], stop_short=0.15)
        self.coverage.last_seen[idx[clear]] = stamp

    # --- events from item_holders ---------------------------------------------------------------

    def _nearest(self, colour: Colour, x: float, y: float, prefer: Iterable[int] = ()) -> Track | None:
        """The track of `colour` an event at the robot's origin (x, y) was about: the item was
        within the pickup radius of the origin, so the nearest track wins; a track the robot
        claimed gets `prefer_bonus` [m] off its distance (it may have drifted), but never beats a
        track that is clearly nearer (the robot drove over a neighbour of its target)."""
        radius = self.params.event_radius
        preferred = {i for i in prefer if i in self.tracks}
        best: tuple[bool, float] | None = None
        out: Track | None = None
        for t in self.tracks.values():
            if t.colour != colour:
                continue
            d = math.hypot(t.x - x, t.y - y)
            if d > radius:
                continue
            key = (t.predicted, d - (self.params.prefer_bonus if t.track_id in preferred else 0.0))
            if best is None or key < best:
                best, out = key, t
        return out

    def on_pickup(self, robot: str, stamp: float, x: float, y: float, colour: Colour) -> int | None:
        """`robot` at (x, y) picked up an item of `colour`; returns the removed track's id."""
        claimed = self.claims.get(robot, RobotClaims(0.0)).claimed
        track = self._nearest(colour, x, y, claimed)
        if track is None:
            self.held_membership[robot] = membership_centre(colour, x, y)
            return None
        self.held_membership[robot] = track.cluster
        self._remove(track.track_id, f"picked up by {robot}")
        return track.track_id

    def on_swap(self, robot: str, stamp: float, x: float, y: float, *, dropped: Colour, picked: Colour) -> int | None:
        """`robot` at (x, y) swapped its `dropped` item for an item of `picked`: the dropped item
        takes the picked one's place and cluster; the held item keeps the dropped one's cluster."""
        claimed = self.claims.get(robot, RobotClaims(0.0)).claimed
        track = self._nearest(picked, x, y, claimed)
        if track is not None:
            where, cluster = track.mean.copy(), track.cluster
            self._remove(track.track_id, f"swapped by {robot}")
        else:
            where, cluster = np.array([x, y]), membership_centre(picked, x, y)
        if self.held_membership.get(robot) is None:
            self.held_membership[robot] = membership_centre(dropped, x, y)
        new = self._new_track(dropped, where, np.eye(2) * 0.06**2, stamp, cluster=cluster)
        return new.track_id

    def on_delivery(self, robot: str, stamp: float, colour: Colour) -> int | None:
        """`robot` delivered an item of `colour`: it respawns somewhere in its cluster."""
        cluster = self.held_membership.pop(robot, None)
        if cluster is None:
            return None
        s = self.params.ghost_sigma
        ghost = self._new_track(
            colour, np.array(cluster), np.eye(2) * s * s, stamp, cluster=cluster, predicted=True, observations=0
        )
        return ghost.track_id

    # --- claims ---------------------------------------------------------------------------------

    def update_claims(self, robot: str, stamp: float, want: Sequence[int], claimed: Sequence[int]) -> None:
        known = self.claims.get(robot)
        if known is not None and stamp < known.stamp:
            return
        self.claims[robot] = RobotClaims(stamp, tuple(want), tuple(claimed))

    def arbitrate(self, now: float) -> dict[int, str]:
        """Grant wanted ids; returns track id -> robot."""
        stale = {r for r, c in self.claims.items() if now - c.stamp > self.params.claim_stale}
        listed: dict[int, set[str]] = {}
        for r, c in self.claims.items():
            if r in stale:
                continue
            for tid in c.claimed:
                listed.setdefault(tid, set()).add(r)
        for tid, robot in list(self.grants.items()):
            held = self.claims.get(robot)
            if tid not in self.tracks or robot in stale or held is None or (tid not in held.want and tid not in held.claimed):
                del self.grants[tid]
        for robot, c in sorted(self.claims.items(), key=lambda rc: (rc[1].stamp, rc[0])):
            if robot in stale:
                continue
            for tid in c.want:
                if tid not in self.tracks or tid in self.grants:
                    continue
                if listed.get(tid, set()) - {robot}:
                    continue  # someone still lists it: wait until they let go
                self.grants[tid] = robot
        return dict(self.grants)

    # --- output ---------------------------------------------------------------------------------

    def snapshot(self) -> list[Track]:
        return sorted(self.tracks.values(), key=lambda t: t.track_id)
