"""What machine a benchmark ran on (for its results file)."""

from __future__ import annotations

import os
import platform
from pathlib import Path


def machine() -> dict:
    import jax  # imported here: callers may set XLA_FLAGS before jax is first imported

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "jax": jax.__version__, "backend": jax.default_backend(),
            "devices": [str(d) for d in jax.devices()], "python": platform.python_version()}
