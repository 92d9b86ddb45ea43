"""The pose service's section of the parameters file: the scan-matching localiser, when the robot
counts as lost, and the global relocalisation that then runs. Every value is read at each scan,
so all may change while a mission runs."""

from __future__ import annotations

from dataclasses import dataclass

from pydantic import BaseModel

from bus_schema.params import apply, group, group_model, section_model, spec
from services.nav.localiser import LocaliserParams
from services.nav.relocalise import RelocaliserParams

SECTION = "pose"


@dataclass(frozen=True)
class LostParams:
    # A mission without kidnapping or odometry noise refuses no scan at all (3 robots, 60 s,
    # seed 0: 0 of 900), so a run of 10 refused ones (2 s of 5 Hz scans) is no passing glitch.
    lost_scans: int = 10  # this many refused scans in a row declare the robot lost
    relocalise: bool = True  # a lost robot relocalises globally (else it stays on odometry)


Localiser = group_model("LocaliserGroup", LocaliserParams, {
    "point_sigma": spec("m", 0.001, 1.0, "per-return measurement noise", live=True),
    "effective_points": spec("", 1.0, 1000.0, "returns counted as independent at most", live=True),
    "huber": spec("m", 0.001, 1.0, "residual beyond which a return is down-weighted", live=True),
    "outlier": spec("m", 0.01, 3.0, "residual beyond which a return is ignored (other robots)", live=True),
    "min_inliers": spec("", 1, 360, "fewer inliers refuse the match", live=True),
    "min_inlier_ratio": spec("", 0.0, 1.0, "a smaller inlier share refuses the match", live=True),
    "max_rms": spec("m", 0.001, 1.0, "inlier residual RMS beyond which the match is refused", live=True),
    "max_iterations": spec("", 1, 100, "scan-matching iterations", live=True),
    "trans_noise": spec("m/m", 0.0, 1.0, "odometry drift per metre driven", live=True),
    "rot_noise": spec("rad/rad", 0.0, 1.0, "odometry drift per radian turned", live=True),
    "rot_per_trans": spec("rad/m", 0.0, 1.0, "heading drift per metre driven", live=True),
    "floor_sigma": spec("m, rad", 0.0, 0.1, "per-scan process noise floor", live=True),
    "max_correction": spec("m", 0.01, 5.0, "a registration that moves the pose further is refused", live=True),
    "localised_sigma": spec("m", 0.01, 5.0, "xy std beyond which the pose is flagged not localised", live=True),
    "point_stride": spec("", 1, 36, "use every n-th return", live=True),
})  # fmt: skip

Lost = group_model("LostGroup", LostParams, {
    "lost_scans": spec("", 1, 1000, "refused scans in a row that declare the robot lost", live=True),
    "relocalise": spec("", None, None, "a lost robot relocalises globally (else it stays on odometry)", live=True),
})  # fmt: skip

Relocaliser = group_model("RelocaliserGroup", RelocaliserParams, {
    "initial_particles": spec("", 100, 200000, "particles spread over the free space at the start", live=True),
    "particles": spec("", 100, 100000, "particles kept after the first resampling", live=True),
    "beams": spec("", 8, 360, "returns of each scan weighed", live=True),
    "hit_sigma": spec("m", 0.01, 1.0, "the hit model's std once annealed", live=True),
    "initial_hit_sigma": spec("m", 0.01, 3.0, "the hit model's std at the first update", live=True),
    "anneal": spec("", 0.0, 1.0, "factor by which the hit std shrinks per update", live=True),
    "random_share": spec("", 0.0, 10.0, "a return's likelihood floor relative to a hit (unmapped things)", live=True),
    "effective_beams": spec("", 1.0, 360.0, "returns counted as independent", live=True),
    "clearance": spec("m", 0.0, 0.5, "particles nearer an obstacle than this are impossible", live=True),
    "trans_noise": spec("m/m", 0.0, 1.0, "motion noise per metre", live=True),
    "rot_noise": spec("rad/rad", 0.0, 1.0, "motion noise per radian", live=True),
    "roughen_xy": spec("m", 0.0, 0.5, "jitter after resampling", live=True),
    "roughen_yaw": spec("rad", 0.0, 0.5, "heading jitter after resampling", live=True),
    "converged_xy": spec("m", 0.001, 1.0, "the cloud's xy std below which it has converged", live=True),
    "converged_yaw": spec("rad", 0.001, 1.0, "the cloud's heading std below which it has converged", live=True),
    "min_updates": spec("", 1, 100, "updates before convergence counts", live=True),
})  # fmt: skip

Section = section_model("PoseSection", {"localiser": Localiser, "lost": Lost, "relocaliser": Relocaliser})


def localiser_params(section: BaseModel) -> LocaliserParams:
    return apply(LocaliserParams(), group(section, "localiser"))


def lost_params(section: BaseModel) -> LostParams:
    return apply(LostParams(), group(section, "lost"))


def relocaliser_params(section: BaseModel) -> RelocaliserParams:
    return apply(RelocaliserParams(), group(section, "relocaliser"))
