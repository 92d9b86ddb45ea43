"""The flags of `auro up`, apart from the command itself, so that what checks or builds an
`auro up` command line (bench profile's --up-args) parses it exactly as `auro up` does without
importing deploy.cli, which imports the bench and chaos commands (no import cycle)."""

from __future__ import annotations

import argparse
from pathlib import Path

from bus_schema.world import DEFAULT_LIDAR_NOISE, DEFAULT_STRATEGY, DEFAULT_WHEEL_ACCELERATION, MAX_ROBOTS
from bus_schema.zconfig import DEFAULT_PORT, port
from deploy import argtypes as a
from deploy import procfile, sched


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Add every `auro up` flag to `p`, with its type, default and help."""
    p.add_argument("--robots", type=a.robots, default=1, help=f"fleet size 1..{MAX_ROBOTS} (default %(default)s)")
    p.add_argument("--duration", type=a.positive_seconds, default=300.0, help="mission length [sim s] (default %(default)g)")
    p.add_argument("--seed", type=int, default=0, help="item placement seed (default %(default)s)")
    p.add_argument("--speed", type=a.speed, default="max", help="target real-time factor, or max (default %(default)s)")
    p.add_argument("--out", type=Path, default=Path("out"), help="output folder (default %(default)s)")
    p.add_argument("--camera", choices=a.CAMERAS, default="fast", help="camera mode: fast or render (default %(default)s)")
    p.add_argument(
        "--strategy", type=a.word, default=DEFAULT_STRATEGY, help="fleet, seed (the report's) or oracle (default %(default)s)"
    )
    p.add_argument("--no-obstacles", action="store_true", help="remove the four static obstacles")
    p.add_argument("--odom-noise", type=a.non_negative, default=None, help="odometry noise for the simulator (default: its own)")
    p.add_argument(
        "--wheel-accel",
        type=a.non_negative,
        metavar="M_S2",
        help="the simulator's wheel acceleration limit [m/s² at the rim], 0 = unlimited "
        f"(default {DEFAULT_WHEEL_ACCELERATION:g}, the TurtleBot3 Gazebo model's max_wheel_acceleration)",
    )
    p.add_argument(
        "--lidar-noise",
        type=a.non_negative,
        metavar="M",
        help=f"the simulator's Gaussian lidar range noise [m], 0 = exact ranges (default {DEFAULT_LIDAR_NOISE:g}, the model's)",
    )
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="exact lock step: the simulator never runs ahead of the robots' loops (repeatable runs, about 40%% slower)",
    )
    p.add_argument("--bag", action="store_true", help="record every sample on the bus to OUT/bus.mcap (auro bag, auro replay)")
    p.add_argument(
        "--view", action="store_true", help="serve rerun's web viewer on 127.0.0.1, streaming the mission live (prints its URL)"
    )
    p.add_argument(
        "--compose",
        action="store_true",
        help="run each robot's controller, pose and nav planner in one process, and the light services in one "
        "(deploy/compose.py); default: one process per service",
    )
    p.add_argument(
        "--sched",
        choices=sched.POLICIES,
        default="batch",
        help="CPU scheduling policy of every process the mission starts: batch (Linux SCHED_BATCH: no wake-up "
        "preemption, fewer context switches) or normal (default %(default)s)",
    )
    p.add_argument("--params", type=Path, metavar="FILE", help="parameters file (see `auro params`); default: built in")
    p.add_argument("--port", type=port, default=DEFAULT_PORT, help="router port on 127.0.0.1 (default %(default)s)")
    p.add_argument("--secure", action="store_true", help="TLS, a user and password per process, access control (deploy/hosts.py)")
    p.add_argument("--host", type=a.word, help="run only this host's share: sim, robot1, ... (deploy/hosts.py)")
    p.add_argument("--connect", metavar="ENDPOINT", help="with --host: the sim router's endpoint, e.g. tls/10.0.0.5:7447")
    p.add_argument("--secure-dir", type=Path, metavar="DIR", help="with --secure: credentials to use (a sim host's OUT/secure)")
    p.add_argument("--procfile", type=Path, default=procfile.DEFAULT_PROCFILE, help="Procfile to run (default: deploy/Procfile)")
    p.add_argument(
        "--ready-timeout",
        type=a.positive_wall_seconds,
        default=90.0,
        help="wall seconds for services to come up (default %(default)g)",
    )
