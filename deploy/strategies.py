"""The controller strategies installed, asked of the controller's own command line.

deploy knows services only by their command lines, so it asks
`python -m services.controller --list-strategies` instead of importing the registry.
"""

from __future__ import annotations

import functools
import subprocess
import sys


@functools.cache
def installed_strategies() -> tuple[str, ...]:
    """Names the controller accepts for --strategy (empty when the controller is missing)."""
    try:
        out = subprocess.run(
            [sys.executable, "-m", "services.controller", "--list-strategies"],
            capture_output=True,
            text=True,
            timeout=60,
            check=True,
        ).stdout
    except (subprocess.SubprocessError, OSError):
        return ()
    return tuple(line.strip() for line in out.splitlines() if line.strip())
