"""The fenced examples of README.md and docs/*.md run as written.

Every ```python, ```bash, ```sh, ```shell and ```console block is an example. The line before its
fence may hold one marker:

- ``<!-- not-run: reason -->``: not run; the reason is required;
- ``<!-- slow -->``: run in the slow tier (``-m slow``);
- ``<!-- fast -->`` or nothing: run in the default tier.

Python blocks are executed in this process with a fresh namespace; shell blocks run in bash
(``set -euo pipefail``) with this interpreter's ``bin`` first on PATH; in ``console`` blocks only
the lines starting with ``$ `` are commands. Each block runs in an empty temporary directory in which
the repository's folders ``fits data neckjax notebooks benchmarks tests`` are linked, so an example may
name repository files (``fits/data/...``) by their relative path; examples write their outputs under
``out/`` or ``results/``, inside the temporary directory.
Other blocks (json, text) are not examples.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
LANGUAGES = {"python": "python", "py": "python", "bash": "shell", "sh": "shell", "shell": "shell",
             "console": "console"}
FENCE = re.compile(r"^(```+|~~~+)\s*([\w+-]*)")
MARKER = re.compile(r"^<!--\s*(.*?)\s*-->$")
# repository folders an example may read by their relative path (examples write under out/ or results/)
LINKED = ("fits", "data", "neckjax", "notebooks", "benchmarks", "tests")
TIMEOUT_S = {"fast": 120, "slow": 1200}


@dataclass(frozen=True)
class Block:
    path: Path
    line: int  # of the opening fence, from 1
    language: str  # python | shell | console
    code: str
    marker: str  # "" | "fast" | "slow" | "not-run: ..." | anything else (an error)

    @property
    def id(self) -> str:
        return f"{self.path.relative_to(REPO).as_posix()}:{self.line}"


def blocks(path: Path) -> list[Block]:
    """Every fenced block of a Markdown file whose language is an example language."""
    lines = path.read_text(encoding="utf-8").splitlines()
    out, i = [], 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        fence, lang, start = m.group(1), m.group(2).lower(), i
        j = i + 1
        while j < len(lines) and not lines[j].startswith(fence):
            j += 1
        if j == len(lines):
            raise AssertionError(f"{path}:{start + 1}: unclosed code fence")
        if lang in LANGUAGES:
            prev = lines[start - 1].strip() if start > 0 else ""
            mk = MARKER.match(prev)
            out.append(Block(path, start + 1, LANGUAGES[lang], "\n".join(lines[start + 1:j]) + "\n",
                             mk.group(1) if mk else ""))
        i = j + 1
    return out


ALL = [b for p in DOCS for b in blocks(p)]


def tier(b: Block) -> str:
    if b.marker.startswith("not-run"):
        return "not-run"
    return "slow" if b.marker == "slow" else "fast"


def params(which: str):
    return [pytest.param(b, id=b.id, marks=[pytest.mark.slow] if which == "slow" else [])
            for b in ALL if tier(b) == which]


def test_markers_are_known_and_not_run_has_a_reason():
    assert ALL, "no examples found"
    bad = []
    for b in ALL:
        if b.marker in ("", "fast", "slow"):
            continue
        m = re.fullmatch(r"not-run:\s*(\S.*)", b.marker)
        if not m or len(m.group(1).strip()) < 10:
            bad.append(f"{b.id}: marker {b.marker!r} (use 'fast', 'slow' or 'not-run: <reason>')")
    assert not bad, "\n".join(bad)


def test_readme_is_short():
    n = len((REPO / "README.md").read_text(encoding="utf-8"))
    assert n <= 10_000, f"README.md has {n} characters (at most 10,000)"


def test_benchmark_results_are_generated_from_the_json_files():
    r = subprocess.run([sys.executable, str(REPO / "benchmarks" / "make_results.py"), "--check"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr


@pytest.fixture
def workdir(tmp_path, monkeypatch):
    for name in LINKED:
        if (REPO / name).exists():
            (tmp_path / name).symlink_to(REPO / name, target_is_directory=True)
    monkeypatch.chdir(tmp_path)
    return tmp_path


def _env() -> dict:
    env = dict(os.environ)
    env["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), env.get("PATH", "")])
    env["PYTHONPATH"] = os.pathsep.join(p for p in [str(REPO), env.get("PYTHONPATH", "")] if p)
    return env


def run_block(b: Block, timeout: float) -> None:
    if b.language == "python":
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            exec(compile(b.code, b.id, "exec"), {"__name__": "__main__"})  # a fresh namespace per block
        print(out.getvalue())
        return
    code = b.code
    if b.language == "console":
        code = "\n".join(line[2:] for line in code.splitlines() if line.startswith("$ ")) + "\n"
    r = subprocess.run(["bash", "-euo", "pipefail", "-c", code], capture_output=True, text=True, env=_env(),
                       timeout=timeout)
    print(r.stdout[-4000:])
    assert r.returncode == 0, f"{b.id} exited with {r.returncode}:\n{r.stdout[-2000:]}\n{r.stderr[-4000:]}"


@pytest.mark.parametrize("block", params("fast"))
def test_example(block, workdir):
    run_block(block, TIMEOUT_S["fast"])


@pytest.mark.parametrize("block", params("slow"))
def test_slow_example(block, workdir):
    run_block(block, TIMEOUT_S["slow"])
