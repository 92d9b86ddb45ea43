"""`python -m services.item_assessment`: serves the Item Assessment queryable."""

from __future__ import annotations

import argparse
import math
import sys

from bus_schema import world
from bus_schema.runtime import run, setup_logging
from bus_schema.zconfig import ZenohSettings, add_zenoh_args, settings_or_refuse
from services.item_assessment import service
from services.item_assessment.assess import Camera


def parse_args(argv: list[str] | None) -> tuple[Camera, ZenohSettings]:
    parser = argparse.ArgumentParser(prog="python -m services.item_assessment", description=__doc__)
    parser.add_argument("--focal-length", type=float, default=world.FOCAL_LENGTH, help="camera focal length [px]")
    parser.add_argument("--item-diameter", type=float, default=world.ITEM_DIAMETER, help="true item diameter [m]")
    add_zenoh_args(parser)
    args = parser.parse_args(argv)
    if not (math.isfinite(args.focal_length) and args.focal_length > 0):
        parser.error(f"--focal-length must be a positive number of pixels, got {args.focal_length}")
    if not (math.isfinite(args.item_diameter) and 0 < args.item_diameter < 10):
        parser.error(f"--item-diameter must be a positive length under 10 m, got {args.item_diameter}")
    settings = settings_or_refuse(parser, args)
    return Camera(args.focal_length, args.item_diameter), settings


def main(argv: list[str] | None = None) -> int:
    camera, settings = parse_args(argv)
    setup_logging(service.PROCESS)
    return run(settings, service.PROCESS, lambda bus, stop: service.run(bus, camera, stop))


if __name__ == "__main__":
    sys.exit(main())
