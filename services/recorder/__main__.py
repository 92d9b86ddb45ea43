"""`python -m services.recorder --out DIR [--robots N] [--grpc-port P [--web-port W]]`: the rerun
recording DIR/recording.rrd; with --grpc-port also served live on 127.0.0.1:P, and with --web-port
the web viewer's page on 127.0.0.1:W (what `auro up --view` passes)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from bus_schema import world
from bus_schema.runtime import run, setup_logging
from bus_schema.zconfig import ZenohSettings, add_zenoh_args, port, settings_or_refuse
from services.recorder import service
from services.recorder.recorder import RecorderSettings


def parse_args(argv: list[str] | None) -> tuple[RecorderSettings, ZenohSettings]:
    parser = argparse.ArgumentParser(prog="python -m services.recorder", description=__doc__)
    parser.add_argument("--out", type=Path, required=True, help="output directory for recording.rrd")
    parser.add_argument("--robots", type=int, default=1, help="fleet size (1..3)")
    parser.add_argument("--grpc-port", type=port, help="also serve the recording live on 127.0.0.1:PORT (rerun gRPC)")
    parser.add_argument("--web-port", type=port, help="serve rerun's web viewer on 127.0.0.1:PORT (needs --grpc-port)")
    add_zenoh_args(parser)
    args = parser.parse_args(argv)
    if args.web_port is not None and args.grpc_port is None:
        parser.error(f"--web-port {args.web_port} needs --grpc-port: the web viewer streams from the recorder's server")
    if args.web_port is not None and args.web_port == args.grpc_port:
        parser.error(f"--web-port {args.web_port} and --grpc-port {args.grpc_port} must differ")
    if args.out.exists() and not args.out.is_dir():
        parser.error(f"--out {args.out} exists and is not a directory")
    if problem := world.fleet_problem(args.robots):
        parser.error(problem)
    zsettings = settings_or_refuse(parser, args)
    return RecorderSettings(out=args.out, robots=args.robots, grpc_port=args.grpc_port, web_port=args.web_port), zsettings


def main(argv: list[str] | None = None) -> int:
    settings, zsettings = parse_args(argv)
    setup_logging(service.PROCESS)
    return run(zsettings, service.PROCESS, lambda bus, stop: service.run(bus, settings, stop))


if __name__ == "__main__":
    sys.exit(main())
