"""`python -m services.pose --robot robotN --robots N [--initial-pose x,y,yaw]`: publishes the map-frame pose."""

from __future__ import annotations

import argparse
import math
import sys

from bus_schema import world
from bus_schema.params import ParamServer, add_params_arg, section_or_refuse, serving
from bus_schema.runtime import run, setup_logging
from bus_schema.zconfig import ZenohSettings, add_zenoh_args, settings_or_refuse
from services.nav.geometry import Pose2
from services.pose import params as pose_params
from services.pose import service
from services.pose.service import PoseSettings


def _parse_pose(text: str) -> Pose2:
    parts = [float(v) for v in text.split(",")]
    if len(parts) != 3 or not all(math.isfinite(v) for v in parts):
        raise ValueError(text)
    return parts[0], parts[1], parts[2]


def parse_args(argv: list[str] | None) -> tuple[PoseSettings, ZenohSettings]:
    parser = argparse.ArgumentParser(prog="python -m services.pose", description=service.__doc__)
    parser.add_argument("--robot", required=True, help="robot id, robot1 .. robot3")
    parser.add_argument("--robots", type=int, default=1, help="fleet size (1..3), for the start pose")
    parser.add_argument("--initial-pose", help="map-frame start pose x,y,yaw [m, m, rad]; default: the fleet's start pose")
    parser.add_argument("--no-obstacles", action="store_true", help="localise on the map without the four obstacles")
    parser.add_argument("--no-localise", action="store_true", help="odometry only (no scan matching)")
    add_params_arg(parser)
    add_zenoh_args(parser)
    args = parser.parse_args(argv)
    if problem := world.fleet_problem(args.robots, args.robot):
        parser.error(problem)
    if args.initial_pose is None:
        initial = world.start_pose(args.robot, args.robots)
    else:
        try:
            initial = _parse_pose(args.initial_pose)
        except ValueError:
            parser.error(f"--initial-pose must be three finite numbers x,y,yaw, got {args.initial_pose!r}")
        if not world.occupancy_grid(not args.no_obstacles).is_free(initial[0], initial[1]):
            parser.error(f"--initial-pose ({initial[0]}, {initial[1]}) is not a free cell of the map")
    zsettings = settings_or_refuse(parser, args)
    params = ParamServer(pose_params.SECTION, section_or_refuse(parser, args.params, pose_params.SECTION, pose_params.Section))
    return PoseSettings(args.robot, args.robots, initial, not args.no_obstacles, not args.no_localise, params), zsettings


def main(argv: list[str] | None = None) -> int:
    settings, zsettings = parse_args(argv)
    setup_logging("pose", settings.robot)
    process = f"pose-{settings.robot}"
    return run(zsettings, process, serving(settings.params, process, lambda bus, stop: service.run(bus, settings, stop)))


if __name__ == "__main__":
    sys.exit(main())
