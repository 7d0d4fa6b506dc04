"""Output directories and files of the commands: checked first, written whole, nothing else deleted.

Every command that writes a directory (``study``, ``sweep``, ``simulate``, ``fit``,
``sensitivity``, ``import-osim``) claims it with :func:`claim_dir` before it computes anything.
A directory written by neckjax holds :data:`MANIFEST`, a JSON file with the command and the
files it wrote. The rules:

- ``--out`` that does not exist, or is empty: it is written.
- ``--out`` that holds a manifest of the same command (a previous output): the files the
  manifest lists are replaced; every other file stays.
- any other non-empty directory: refused (``OutputError``, exit status 2), unless ``--force``;
  with ``--force`` the files a manifest lists (of any command) are replaced and every other file
  stays, and a file of the user where the command writes one is still refused.
- ``--out`` that is a file, or whose parent is a file, or a parent that cannot be written:
  refused.

A one-shot command writes into a fresh temporary sibling of ``--out`` and moves it into place
(:meth:`OutputDir.commit`): one rename when ``--out`` is new or empty, else one rename per file
into ``--out``. A command that writes as it goes (``sweep``, ``fit``'s checkpoint) writes each
file atomically into ``--out`` and records it in the manifest (:meth:`OutputDir.record`).

Commands that write one file (``pose-analysis``, ``export-osim``) claim it with
:func:`claim_file`: an existing file is replaced only with ``--force``, a directory never.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

from .files import write_text_atomic

MANIFEST = ".neckjax-manifest.json"


class OutputError(ValueError):
    """An output path that cannot be used (one line, exit status 2)."""


def _check_parent(path: Path) -> None:
    """The nearest existing ancestor of ``path`` must be a writable directory."""
    anc = path.parent
    while not anc.exists():
        if anc == anc.parent:
            break
        anc = anc.parent
    if not anc.is_dir():
        raise OutputError(f"{path}: {anc} is a file, not a directory")
    if not os.access(anc, os.W_OK | os.X_OK):
        raise OutputError(f"{path}: cannot write in {anc} (permission denied)")


def read_manifest(out: Path) -> dict | None:
    """The manifest of directory ``out``, or None (none, or unreadable)."""
    p = Path(out) / MANIFEST
    try:
        m = json.loads(p.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(m, dict) or not isinstance(m.get("files"), list) or not isinstance(m.get("command"), str):
        return None
    return m


def _entries(out: Path) -> list[str]:
    """Relative paths of every file under ``out`` (the manifest excluded), sorted."""
    return sorted(str(f.relative_to(out)) for f in out.rglob("*") if (f.is_file() or f.is_symlink())
                  and f.name != MANIFEST)


def _safe_rel(rel: str) -> bool:
    p = Path(rel)
    return not p.is_absolute() and ".." not in p.parts and rel not in ("", ".")


class OutputDir:
    """A claimed output directory (see the module docstring); make one with :func:`claim_dir`."""

    def __init__(self, out: Path, command: str, force: bool, previous: dict | None):
        self.out = out
        self.command = command
        self.force = force
        self.previous = previous  # manifest found in out (None: out is new or empty, or foreign with --force)
        self.listed = {r for r in (previous or {}).get("files", []) if isinstance(r, str) and _safe_rel(r)}
        self.files: set[str] = set()  # written by this call (in-place mode)
        self._staging: Path | None = None

    @property
    def resumable(self) -> bool:
        """``out`` holds a previous output of this command (a sweep or fit may continue it)."""
        return self.previous is not None and self.previous.get("command") == self.command

    def check_names(self, names) -> None:
        """Refuse when a file or folder of the user sits where the command writes ``names`` (relative)."""
        own = self.listed | self.files
        for rel in names:
            dst = self.out / rel
            if dst.exists() and not dst.is_dir() and rel not in own:
                raise OutputError(f"{self.out}: {rel} exists and was not written by neckjax; nothing replaced")
            if dst.is_dir() and not any(x == rel or x.startswith(rel + "/") for x in own):
                if any(dst.iterdir()):
                    raise OutputError(f"{self.out}: {rel}/ exists and was not written by neckjax; nothing replaced")

    # --- one-shot commands: a temporary sibling moved into place ---------------------------------

    def staging(self) -> Path:
        """A fresh, empty temporary directory next to ``out`` to write the outputs into."""
        if self._staging is None:
            self.out.parent.mkdir(parents=True, exist_ok=True)
            self._staging = Path(tempfile.mkdtemp(prefix=f".{self.out.name}.", dir=self.out.parent))
        return self._staging

    def discard(self) -> None:
        if self._staging is not None:
            shutil.rmtree(self._staging, ignore_errors=True)
            self._staging = None

    def commit(self) -> list[str]:
        """Move the staged files into ``out``; returns their relative paths."""
        tmp = self.staging()
        new = _entries(tmp)
        self.check_names(new)
        manifest = {"command": self.command, "files": new}
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n")
        try:
            if not self.out.exists() or (self.out.is_dir() and not any(self.out.iterdir())):
                os.replace(tmp, self.out)  # one rename (onto an empty directory too)
                self._staging = None
                return new
            for rel in sorted((self.listed | self.files) - set(new)):  # its earlier files this output has not
                self._remove(rel)
            for rel in new:
                dst = self.out / rel
                dst.parent.mkdir(parents=True, exist_ok=True)
                os.replace(tmp / rel, dst)
            os.replace(tmp / MANIFEST, self.out / MANIFEST)
        finally:
            self.discard()
        return new

    # --- commands that write as they go ------------------------------------------------------------

    def open_in_place(self) -> None:
        """Create ``out`` for writing in place; a previous output of another command (``--force``)
        or of a call that starts afresh loses the files its manifest lists."""
        self.out.mkdir(parents=True, exist_ok=True)
        if not self.resumable:
            for rel in sorted(self.listed):
                self._remove(rel)
            self.listed = set()
            self.previous = None
        else:
            self.files = set(self.listed)
        self._write_manifest()

    def start_afresh(self) -> None:
        """In place: drop a previous output of this command (its listed files) and start empty."""
        for rel in sorted(self.listed | self.files):
            self._remove(rel)
        self.listed, self.files, self.previous = set(), set(), None
        self._write_manifest()

    def record(self, *rels: str) -> None:
        """Add files (relative paths, already written) to the manifest."""
        new = {str(r) for r in rels} - self.files
        if new:
            self.files |= new
            self._write_manifest()

    def forget(self, *rels: str) -> None:
        """Remove listed files (written by this command) and drop them from the manifest."""
        for rel in rels:
            if rel in self.files or rel in self.listed:
                self._remove(rel)
                self.files.discard(rel)
                self.listed.discard(rel)
        self._write_manifest()

    def _write_manifest(self) -> None:
        write_text_atomic(json.dumps({"command": self.command, "files": sorted(self.files)}, indent=1) + "\n",
                          self.out / MANIFEST)

    def _remove(self, rel: str) -> None:
        p = self.out / rel
        if p.is_file() or p.is_symlink():
            p.unlink()
            d = p.parent
            while d != self.out and d.is_dir() and not any(d.iterdir()):  # folders it emptied
                d.rmdir()
                d = d.parent


def claim_dir(out, command: str, force: bool = False, names=()) -> OutputDir:
    """Check an output directory before any computation (module docstring); raises OutputError.

    ``names``: relative paths the command will write, when known (checked against a user's files).
    """
    out = Path(out)
    if out.name in ("", ".", ".."):  # "." or "..": its temporary sibling goes next to the real directory
        out = out.resolve()
    if out.is_symlink() and not out.exists():
        raise OutputError(f"{out}: a broken symbolic link")
    if out.exists() and not out.is_dir():
        raise OutputError(f"{out}: exists and is not a directory (--out names an output directory)")
    _check_parent(out)
    previous = None
    if out.is_dir():
        if not os.access(out, os.W_OK | os.X_OK):
            raise OutputError(f"{out}: cannot write in it (permission denied)")
        man = read_manifest(out)
        content = [p.name for p in out.iterdir()]
        if man is not None and man["command"] == command:
            previous = man
        elif content:
            if not force:
                what = (f"holds the output of `{man['command']}`" if man is not None else
                        f"is not empty and holds files neckjax did not write (e.g. {sorted(content)[0]!r})")
                raise OutputError(f"{out}: {what}; choose another --out, or pass --force to write into it "
                                  "(only files neckjax wrote there are replaced)")
            previous = man
    od = OutputDir(out, command, force, previous)
    od.check_names(names)
    return od


def claim_file(path, force: bool = False, suffix: str | None = None) -> Path:
    """Check an output file before any computation; raises OutputError. An existing file is
    replaced only with ``force`` (the command writes that one file, atomically)."""
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"{path}: is a directory (--out names an output file)")
    if suffix is not None and path.suffix != suffix:
        raise OutputError(f"{path}: the output file must end in {suffix}")
    _check_parent(path)
    if path.exists() and not force:
        raise OutputError(f"{path}: exists; choose another --out, or pass --force to replace it")
    return path


def add_force_argument(parser) -> None:
    parser.add_argument("--force", action="store_true",
                        help="write into an --out that holds other files (only files neckjax wrote there are "
                             "replaced; nothing else is deleted)")
