"""`python -m simulator.export_map DIR`: write the arena's occupancy map as a ROS map_server
PGM + YAML pair, rasterised from the same `bus_schema.world` shapes the simulator builds its
pybullet world from."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from bus_schema import world
from bus_schema.runtime import setup_logging

log = logging.getLogger("auro.simulator.export_map")


def export_map(directory: Path, with_obstacles: bool = True, name: str = "map") -> Path:
    """Write `name.pgm` and `name.yaml` into `directory`; returns the YAML path."""
    return world.occupancy_grid(with_obstacles).write_pgm(directory, name)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m simulator.export_map", description=__doc__)
    parser.add_argument("directory", type=Path, help="where to write the map files")
    parser.add_argument("--no-obstacles", action="store_true", help="the arena without its four obstacles")
    parser.add_argument("--name", default="map", help="file stem (default map)")
    args = parser.parse_args(argv)
    if not args.name or "/" in args.name:
        parser.error(f"--name must be a plain file stem, got {args.name!r}")
    if args.directory.exists() and not args.directory.is_dir():
        parser.error(f"{args.directory} exists and is not a directory")
    setup_logging("export_map")
    yaml = export_map(args.directory, not args.no_obstacles, args.name)
    log.info("wrote %s and %s", yaml, yaml.with_suffix(".pgm"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
