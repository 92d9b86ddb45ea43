"""`python -m services.logger --out DIR`: the data logger, writing DIR/log.csv."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from bus_schema.runtime import run, setup_logging
from bus_schema.zconfig import ZenohSettings, add_zenoh_args, settings_or_refuse
from services.logger import service
from services.logger.service import LoggerSettings


def parse_args(argv: list[str] | None) -> tuple[LoggerSettings, ZenohSettings]:
    parser = argparse.ArgumentParser(prog="python -m services.logger", description=__doc__)
    parser.add_argument("--out", type=Path, required=True, help="output directory for log.csv")
    add_zenoh_args(parser)
    args = parser.parse_args(argv)
    if args.out.exists() and not args.out.is_dir():
        parser.error(f"--out {args.out} exists and is not a directory")
    zsettings = settings_or_refuse(parser, args)
    return LoggerSettings(args.out), zsettings


def main(argv: list[str] | None = None) -> int:
    settings, zsettings = parse_args(argv)
    setup_logging(service.PROCESS)
    return run(zsettings, service.PROCESS, lambda bus, stop: service.run(bus, settings, stop))


if __name__ == "__main__":
    sys.exit(main())
