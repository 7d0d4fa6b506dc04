"""Process-wide JAX switches a command sets before its first computation."""

from __future__ import annotations

from pathlib import Path


def enable_x64(precision: str = "float64"):
    import jax

    jax.config.update("jax_enable_x64", precision == "float64")
    _enable_compilation_cache()


def _enable_compilation_cache():
    """JAX's persistent compilation cache, so a repeated command with the same topology does not
    recompile: directory ``$NECKJAX_COMPILATION_CACHE`` ("off" disables it), by default
    ``$XDG_CACHE_HOME/neckjax/xla`` (``~/.cache/neckjax/xla``). Takes effect before the first compile."""
    import os

    import jax

    d = os.environ.get("NECKJAX_COMPILATION_CACHE", "")
    if d.lower() in ("off", "0", "none", "false"):
        return
    if not d:
        d = str(Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "neckjax" / "xla")
    jax.config.update("jax_compilation_cache_dir", d)
    # every program, the small ones of eager operations too (building a cohort's subjects runs ~90
    # of them at ~20 ms of compilation each; a cached command reads them back instead)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    # JAX does not store executables with host callbacks, and equinox's default runtime checks
    # (diffrax's checks of ts and dt0) are host callbacks. The entry points (``neckjax.__main__``)
    # therefore set EQX_ON_ERROR=nan before equinox is imported: the checks become NaNs, which the
    # commands report as failed runs (the inputs they check are validated before that). Where
    # equinox was imported first (a command called from Python), programs with such checks are
    # compiled as usual and not stored.
