"""The pose service's section of the parameters file: the scan-matching localiser. Every value
is read at each scan, so all may change while a mission runs."""

from __future__ import annotations

from pydantic import BaseModel

from bus_schema.params import apply, group, group_model, section_model, spec
from services.nav.localiser import LocaliserParams

SECTION = "pose"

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

Section = section_model("PoseSection", {"localiser": Localiser})


def localiser_params(section: BaseModel) -> LocaliserParams:
    return apply(LocaliserParams(), group(section, "localiser"))
