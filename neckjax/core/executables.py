"""Compiled programs kept on disk, so that a repeated command skips tracing as well as compiling.

JAX's persistent compilation cache (``neckjax.cli.commands``) saves the XLA compilation of a repeated
call, but the call is still traced and lowered first to find its cache entry: seconds for the
sweep's kernel (``benchmarks/RESULTS.md``). :func:`compile_cached` stores the compiled
executable itself (``jax.experimental.serialize_executable``) beside that cache, under a key made
of everything that shapes the program — the caller's key (options, output times, lanes), the
argument structure (the model's static topology included), shapes, dtypes and shardings, the
devices, ``XLA_FLAGS`` and ``EQX_ON_ERROR``, the versions of jax, jaxlib, equinox and diffrax, and
the source of every neckjax module — and loads it on the next call with the same key. Any other
change (a new neckjax source, another topology) is a new key and compiles afresh. An entry that
cannot be read is compiled again; nothing is stored when the compilation cache is off.

A program to be stored is compiled with JAX's persistent cache switched off: an executable that
JAX read back from that cache serializes without all of its functions (it loads, then fails when
run with ``NOT_FOUND: Function ... not found``, or runs at half speed: the sweep's kernel did,
2026-12-16), which is what a new key over an unchanged program (e.g. after an edit elsewhere in
neckjax) would otherwise store. JAX decides once per process whether its cache is in use, so the
switch resets that decision (``compilation_cache.reset_cache``) before and after; without the
reset, a process that had compiled anything before (every command does) still read the program
from the cache. (That is the likelier cause of what was once read as "a fresh compilation
serializes incomplete in a process that has run programs from JAX's cache", seen with the balance
terms of :mod:`neckjax.study.cohort`; with the reset they are kept too.) A stored program that still
fails on its first call with ``NOT_FOUND`` is compiled
afresh, stored again, and the call repeated: such an entry costs a compilation, never a result.

Loading a stored program takes a second or two (XLA links its code) and releases the GIL, so a
command can start it before it knows the program's key: :class:`Prefetch` reads which program a
``hint`` (e.g. a sweep spec's hash) led to last time and loads it in a background thread while
the command builds its inputs; :func:`compile_cached` takes that program only if its full key
names the same file, and otherwise loads or compiles as without it.
"""

from __future__ import annotations

import hashlib
import os
import pickle
import threading
from functools import lru_cache
from pathlib import Path

_PACKAGES = ("jax", "jaxlib", "equinox", "diffrax", "lineax", "optimistix")


@lru_cache(maxsize=1)
def source_fingerprint() -> str:
    """SHA-256 of every neckjax source file and of the versions of the libraries it traces through."""
    from importlib import metadata

    h = hashlib.sha256()
    root = Path(__file__).resolve().parent.parent
    for p in sorted(root.rglob("*.py")):
        h.update(str(p.relative_to(root)).encode())
        h.update(p.read_bytes())
    for pkg in _PACKAGES:
        try:
            h.update(f"{pkg}={metadata.version(pkg)}".encode())
        except metadata.PackageNotFoundError:
            h.update(f"{pkg}=none".encode())
    return h.hexdigest()


def executable_dir() -> Path | None:
    """``<compilation cache>/executables``, or None when JAX's persistent cache is off or
    ``$NECKJAX_COMPILATION_CACHE`` is "off" (JAX's cache may then still be in use)."""
    import jax

    if os.environ.get("NECKJAX_COMPILATION_CACHE", "").lower() in ("off", "0", "none", "false"):
        return None
    d = jax.config.jax_compilation_cache_dir
    return Path(d) / "executables" if d else None


def _leaf_signature(x) -> str:
    sharding = getattr(x, "sharding", None)
    spec = getattr(sharding, "spec", None)
    return f"{getattr(x, 'shape', ())}/{getattr(x, 'dtype', type(x).__name__)}/{spec}"


def program_key(key: str, args, devices) -> str:
    """The on-disk name of the program ``key`` applied to ``args`` on ``devices``."""
    import jax

    leaves, treedef = jax.tree.flatten(args)
    h = hashlib.sha256()
    for part in (key, str(treedef), ";".join(_leaf_signature(x) for x in leaves),
                 ",".join(f"{d.platform}:{d.id}" for d in devices), os.environ.get("XLA_FLAGS", ""),
                 os.environ.get("EQX_ON_ERROR", ""), str(jax.config.jax_enable_x64), source_fingerprint()):
        h.update(part.encode())
        h.update(b"\0")
    return h.hexdigest()


class CachedProgram:
    """A compiled program of pytree arguments; call it like the jitted function it came from."""

    def __init__(self, compiled, treedef, loaded: bool, recompile=None):
        self.compiled, self._treedef, self.loaded = compiled, treedef, loaded
        self.prefetched = False  # loaded by a Prefetch
        self._recompile = recompile  # loaded programs: compile afresh if the stored one cannot run

    def __call__(self, *args):
        import jax

        leaves, treedef = jax.tree.flatten(args)
        if treedef != self._treedef:
            raise ValueError("arguments of another structure than the program was compiled for")
        if self._recompile is None:
            return self.compiled(*leaves)
        try:
            out = self.compiled(*leaves)
            jax.block_until_ready(out)
        except jax.errors.JaxRuntimeError as e:
            if "NOT_FOUND" not in str(e):
                raise
            self.compiled, self.loaded = self._recompile(), False
            out = self.compiled(*leaves)
        self._recompile = None
        return out

    def memory_analysis(self):
        return self.compiled.memory_analysis()


def _load(path: Path, devices):
    """The stored program at ``path`` loaded onto ``devices``, or None if it cannot be read."""
    try:
        from jax.experimental.serialize_executable import deserialize_and_load

        payload, in_tree, out_tree = pickle.loads(path.read_bytes())
        return deserialize_and_load(payload, in_tree, out_tree, execution_devices=list(devices))
    except Exception:  # noqa: BLE001  (unreadable or stale entry: the caller compiles again)
        return None


def _hint_file(d: Path, hint: str) -> Path:
    return d / "hints" / f"{hashlib.sha256((hint + source_fingerprint()).encode()).hexdigest()}.txt"


class Prefetch:
    """The program that ``hint`` led to last time, loading in a background thread (see the module
    docstring); a no-op without a stored program, a compilation cache, or with several processes."""

    def __init__(self, hint: str, devices, directory: Path | None = None):
        import jax

        self.hint, self.path, self._program = hint, None, None
        self._dir = (directory or executable_dir()) if jax.process_count() == 1 else None
        self._thread = None
        if self._dir is None:
            return
        try:
            name = _hint_file(self._dir, hint).read_text().strip()
        except OSError:
            return
        self.path = self._dir / name
        self._thread = threading.Thread(target=self._run, args=(list(devices),), daemon=True)
        self._thread.start()

    def _run(self, devices):
        self._program = _load(self.path, devices)

    def take(self, path: Path | None):
        """The loaded program if it is the one at ``path`` (waits for the load), else None."""
        if self._thread is None or path is None or path != self.path:
            return None
        self._thread.join()
        program, self._program = self._program, None
        return program

    def remember(self, path: Path | None) -> None:
        """Record that ``hint`` leads to the program at ``path`` (atomically; nothing without one)."""
        if self._dir is None or path is None or path == self.path:
            return
        try:
            f = _hint_file(self._dir, self.hint)
            f.parent.mkdir(parents=True, exist_ok=True)
            tmp = f.with_suffix(f".tmp{os.getpid()}")
            tmp.write_text(path.name + "\n")
            os.replace(tmp, f)
        except OSError:
            pass


def compile_cached(fn, args: tuple, key: str, devices, directory: Path | None = None,
                   prefetch: Prefetch | None = None) -> CachedProgram:
    """Compile the jitted ``fn`` for ``args`` (a tuple of pytrees), or load it from disk.

    ``key`` names everything the arguments do not show that shapes the program (static options,
    closed-over constants). ``devices``: the devices the program runs on. ``directory``: where
    programs are kept (default :func:`executable_dir`). ``prefetch``: a :class:`Prefetch` started
    earlier; its program is used when it is the one this key names, and the key is remembered for
    its hint.
    """
    return compile_cached_many([(fn, args, key)], devices, directory, prefetch)[0]


def compile_cached_many(specs: list, devices, directory: Path | None = None,
                        prefetch: Prefetch | None = None) -> list[CachedProgram]:
    """:func:`compile_cached` for several programs ``specs``, a list of ``(fn, args, key)``, on the
    same ``devices``: the stored ones are loaded, the others compiled side by side, a thread
    each (XLA compiles without holding the GIL, so with a core to spare they take about as long
    as the longest of them), with JAX's persistent cache switched off once for all of them."""
    import jax

    d = (directory or executable_dir()) if jax.process_count() == 1 else None  # multi-process: not stored
    programs, todo, paths = [None] * len(specs), [], []
    for i, (fn, args, key) in enumerate(specs):
        leaves, treedef = jax.tree.flatten(args)
        flat = jax.jit(lambda *xs, fn=fn, treedef=treedef: fn(*jax.tree.unflatten(treedef, xs)))
        path = d / f"{program_key(key, args, devices)}.bin" if d is not None else None
        loaded = prefetch.take(path) if prefetch is not None else None
        prefetched = loaded is not None
        if loaded is None and path is not None and path.is_file():
            loaded = _load(path, devices)
        if loaded is not None:
            programs[i] = CachedProgram(loaded, treedef, loaded=True,
                                        recompile=lambda f=flat, x=leaves, p=path: _compile_and_store([(f, x, p)])[0])
            programs[i].prefetched = prefetched
        else:
            todo.append((i, flat, leaves, path, treedef))
        paths.append(path)
    compiled = _compile_and_store([(flat, leaves, path) for _, flat, leaves, path, _ in todo])
    for (i, _, _, _, treedef), c in zip(todo, compiled):
        programs[i] = CachedProgram(c, treedef, loaded=False)
    for path in paths:
        if prefetch is not None and path is not None and path.is_file():
            prefetch.remember(path)
    return programs


def _compile_and_store(items: list) -> list:
    """Compile each ``(flat, leaves, path)`` of ``items`` (side by side when there are several);
    with a ``path``, afresh (not from JAX's persistent cache, whose executables do not serialize
    whole) and stored there."""
    import jax

    if not items:
        return []
    def compile_all():
        lowered = [flat.lower(*leaves) for flat, leaves, _ in items]  # tracing holds the GIL
        if len(lowered) == 1:
            return [lowered[0].compile()]
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(len(lowered)) as pool:
            return list(pool.map(lambda lo: lo.compile(), lowered))

    if all(path is None for _, _, path in items):
        return compile_all()
    from jax.experimental.compilation_cache import compilation_cache

    # JAX decides once per process whether its cache is used: the switch needs that decision reset
    was = jax.config.jax_enable_compilation_cache
    jax.config.update("jax_enable_compilation_cache", False)
    compilation_cache.reset_cache()
    try:
        compiled = compile_all()
    finally:
        jax.config.update("jax_enable_compilation_cache", was)
        compilation_cache.reset_cache()
    for c, (_, _, path) in zip(compiled, items):
        if path is not None:
            _store(c, path)
    return compiled


def _store(compiled, path: Path) -> None:
    """Write ``compiled`` to ``path`` (atomically); nothing when it cannot be serialized or written."""
    try:
        from jax.experimental.serialize_executable import serialize

        payload, in_tree, out_tree = serialize(compiled)
        if pickle.loads(pickle.dumps(out_tree)) != out_tree:  # e.g. equinox modules: return plain containers
            raise ValueError("the program's output structure does not survive pickling")
        blob = pickle.dumps((payload, in_tree, out_tree))
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".tmp{os.getpid()}")
        tmp.write_bytes(blob)
        os.replace(tmp, path)
    except Exception:  # noqa: BLE001  (not serializable here, or no room: the program still runs)
        pass
