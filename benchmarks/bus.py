"""Bus benchmark across processes through a real router: pub/sub throughput (Odometry and a
360-ray LaserScan, decoded and validated by the receiver as services do) and query round trip.

Run: `.venv/bin/python -m benchmarks.bus [--odom N] [--scans N] [--queries N]`. It starts its own
router on a free loopback port and a peer process; every figure is measured in this one run. The
measurement itself is `deploy.bench.probe` (also used by `auro bench speed` during a mission).
"""

from __future__ import annotations

import argparse
import asyncio
import socket
import sys

from bus_schema import runtime
from deploy.bench.probe import ProbeSizes, Throughput, measure_idle


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _throughput_line(t: Throughput) -> str:
    lost = t.sent - t.received
    return (
        f"{t.label:<10} {t.size:>5} B  sent {t.sent:>6} at {t.send_rate:>9.0f} msg/s  received {t.received:>6} at "
        f"{t.receive_rate:>9.0f} msg/s ({t.megabytes_per_s:6.1f} MB/s)  lost {lost} ({100 * lost / max(t.sent, 1):.1f} %)"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.bus", description=__doc__)
    parser.add_argument("--odom", type=int, default=20000, help="Odometry messages to send (default %(default)s)")
    parser.add_argument("--scans", type=int, default=3000, help="LaserScan messages to send (default %(default)s)")
    parser.add_argument("--queries", type=int, default=2000, help="sequential queries (default %(default)s)")
    args = parser.parse_args(argv)
    for name in ("odom", "scans", "queries"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} must be at least 1, got {getattr(args, name)}")
    runtime.setup_logging("bench", level="WARNING")
    figures = asyncio.run(measure_idle(ProbeSizes(args.odom, args.scans, args.queries), _free_port()))
    sys.stdout.write("bus benchmark: 2 processes through one zenoh router on loopback\n")
    sys.stdout.write(_throughput_line(figures.odometry) + "\n")
    sys.stdout.write(_throughput_line(figures.scan) + "\n")
    echo = figures.echo
    sys.stdout.write(
        f"query      {echo.count} sequential round trips: p50 {echo.p50_ms:.3f} ms  p99 {echo.p99_ms:.3f} ms  "
        f"max {echo.max_ms:.3f} ms\n"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
