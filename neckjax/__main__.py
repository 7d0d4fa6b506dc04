"""``python -m neckjax <command>``; see ``python -m neckjax --help``."""

import os
import sys

SHARDED_COMMANDS = ("sweep", "study")  # they shard their runs over the local devices


def sweep_host_devices(argv, environ, cores=None):
    """XLA_FLAGS for ``sweep`` and ``study``: one host CPU device per core unless the user chose a count.

    Both shard their runs over the local devices; on a CPU one device per core is about twice one
    device whose threads share the cores (benchmarks/RESULTS.md). The flag must be set before JAX
    starts, so it is set here, in a fresh process, and not for a multi-process sweep.
    Returns the new XLA_FLAGS, or None to leave the environment as it is.
    """
    flags = environ.get("XLA_FLAGS", "")
    if (not argv or argv[0] not in SHARDED_COMMANDS or "--coordinator" in argv
            or "xla_force_host_platform_device_count" in flags):
        return None
    if cores is None:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return None if cores < 2 else f"{flags} --xla_force_host_platform_device_count={cores}".strip()


COMPILE_LEVEL = "--xla_backend_optimization_level=1"


def compile_level(flags: str) -> str:
    """XLA_FLAGS with LLVM's optimisation level 1 for the compiled programs, unless the user chose one.

    Level 1 compiles the solver programs 5-30 % faster than XLA's default (3), and they run as fast
    or faster (benchmarks/RESULTS.md, the vector field): their time goes to many small operations,
    which the expensive passes do not speed up."""
    return flags if "xla_backend_optimization_level" in flags else f"{flags} {COMPILE_LEVEL}".strip()


def run(argv) -> None:
    """Run the command line on ``argv`` and exit: ``python -m neckjax`` and the ``neckjax`` script.

    Sets the host-device flag and the compile level first (:func:`compile_level`); they take effect
    only if JAX has not started yet.
    """
    flags = sweep_host_devices(argv, os.environ)
    os.environ["XLA_FLAGS"] = compile_level(os.environ.get("XLA_FLAGS", "") if flags is None else flags)
    # equinox reads it once, when imported: runtime checks as NaNs (reported as failed runs) keep
    # the programs free of host callbacks, so JAX's persistent cache can store them
    os.environ.setdefault("EQX_ON_ERROR", "nan")

    from .cli.commands import main

    raise SystemExit(main(list(argv)))


def console_main() -> None:
    """The ``neckjax`` console script: exactly ``python -m neckjax`` (host devices included)."""
    run(sys.argv[1:])


if __name__ == "__main__":
    run(sys.argv[1:])
