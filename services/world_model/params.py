"""The world model's section of the parameters file: the item fusion (`FusionParams`, of the
mapping library) and the service's own timing (`ServiceParams`). Both are read at each use, so
all may change while a mission runs (`auro param set world_model fusion.gate 9.2`). The
controllers' local stand-in model (services/controller/belief.py, while the shared map is stale)
keeps `FusionParams`' defaults.

Not parameters: the period the service ticks at (service.PERIOD, 0.1 s: the simulator's camera
frames come at that rate), and the camera model's error figures (services/mapping/camera.py: BEARING_SIGMA, POSITION_SIGMA,
range_sigma), which describe the simulator's camera and are shared with the controllers' own
camera model, so one process must not tune them apart from the others.
"""

from __future__ import annotations

from dataclasses import dataclass

from pydantic import BaseModel

from bus_schema.params import apply, group, group_model, section_model, spec
from services.mapping.fusion import FusionParams
from services.mapping.history import FRAME_WAIT

SECTION = "world_model"


@dataclass(frozen=True)
class ServiceParams:
    """pose_wait: a detection waits at most this long for the pose at its stamp [sim s];
    coverage_period: between two `world/coverage` messages [sim s]; stats_period: between two
    log lines of counts [sim s]."""

    pose_wait: float = FRAME_WAIT  # the same wait as the controller's own frames
    coverage_period: float = 1.0
    stats_period: float = 30.0


Fusion = group_model("WorldModelFusionGroup", FusionParams, {
    "gate": spec("", 0.1, 100.0, "chi-square gate of a detection-to-track match (2 dof; 13.8 is 99.9 %)", live=True),
    "max_gate": spec("m", 0.01, 2.0, "Euclidean cap on a match (items of one cluster are >= 0.3 m apart)", live=True),
    "misses_to_remove": spec("", 1, 100, "reliable views without a detection before a track is dropped", live=True),
    "ghost_misses": spec("", 1, 100, "full views of a predicted respawn's disc without a detection before it is dropped",
                         live=True),
    "ghost_sigma": spec("m", 0.01, 2.0, "spread of a predicted respawn", live=True),
    "ghost_gate": spec("m", 0.01, 2.0, "how far from its cluster centre a detection confirms a predicted respawn", live=True),
    "process_noise": spec("m^2/s", 0.0, 1.0, "position variance growth (keeps old estimates open to correction)", live=True),
    "merge_distance": spec("m", 0.0, 1.0, "same-colour tracks closer than this are one item", live=True),
    "event_radius": spec("m", 0.01, 2.0, "how far from the robot an item event's track may be", live=True),
    "prefer_bonus": spec("m", 0.0, 1.0, "head start of the robot's claimed track in matching an event", live=True),
    "sigma_floor": spec("m", 0.0, 1.0, "smallest published sigma", live=True),
    "claim_stale": spec("s", 0.1, 600.0, "a robot silent this long loses its grants", live=True),
    "miss_range": spec("m", 0.3, 3.4, "farthest camera distance at which a missed detection counts (limit ~3.4 m)", live=True),
})  # fmt: skip

Service = group_model("WorldModelServiceGroup", ServiceParams, {
    "pose_wait": spec("s", 0.0, 5.0, "a detection waits at most this long (sim time) for the pose at its stamp", live=True),
    "coverage_period": spec("s", 0.1, 60.0, "sim time between two world/coverage messages", live=True),
    "stats_period": spec("s", 1.0, 3600.0, "sim time between two log lines of counts", live=True),
})  # fmt: skip

Section = section_model("WorldModelSection", {"fusion": Fusion, "service": Service})


def fusion_params(section: BaseModel) -> FusionParams:
    return apply(FusionParams(), group(section, "fusion"))


def service_params(section: BaseModel) -> ServiceParams:
    return apply(ServiceParams(), group(section, "service"))


def check(section: BaseModel) -> tuple[FusionParams, ServiceParams]:
    """Both dataclasses of a section (the whole file's check, deploy/params.py)."""
    return fusion_params(section), service_params(section)
