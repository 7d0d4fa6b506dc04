"""The package as installed: its data, the README's quick start as .ci/run reads it, the console
script, the public names, and the commands' defaults that read the packaged files."""

from __future__ import annotations

import hashlib
import json
import os
import re
import subprocess
import sys
import textwrap
import tomllib
import warnings
import zipfile
from pathlib import Path

import pytest

import neckjax
from neckjax.cli.commands import main
from neckjax.params import resources

REPO = Path(__file__).resolve().parent.parent
CI = REPO / ".ci" / "run"
OSIM_SHA256 = "4071466939c7bcde6fd7f100bf59427704e61e9add539dd9bd0b7194bd4f1469"


def readme_quick_start(text: str) -> list[str]:
    """The lines of the first ```bash block of the '## Quick start' section (a second reader,
    independent of the awk one in .ci/run)."""
    sec = re.search(r"^## Quick start[ \t]*\n(.*?)(?=^## |\Z)", text, flags=re.S | re.M)
    assert sec, "README.md has no '## Quick start' section"
    block = re.search(r"^```bash[ \t]*\n(.*?)^```", sec.group(1), flags=re.S | re.M)
    assert block, "the quick start has no bash block"
    return block.group(1).splitlines()


def ci_quick_start(readme: Path) -> list[str]:
    r = subprocess.run(["bash", str(CI), "--print-quick-start", str(readme)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    return r.stdout.splitlines()


def test_readme_quick_start_is_two_commands_and_ci_runs_them():
    lines = readme_quick_start((REPO / "README.md").read_text())
    assert lines == ['pip install ".[test]" && neckjax study --out results/study', "python -m pytest -q"]
    assert ci_quick_start(REPO / "README.md") == lines
    # results/ (the study's output) is ignored by git
    assert "/results/" in (REPO / ".gitignore").read_text().split()


def test_ci_reads_only_the_quick_start_block(tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text(textwrap.dedent("""\
        # x

        ```bash
        echo not this one
        ```

        ## Quick start

        Some text, then a Python block:

        ```python
        print("nor this")
        ```

        ```bash
        first command && second
        python -m pytest -q
        ```

        ```bash
        echo a later block
        ```

        ## Next

        ```bash
        echo nor a later section
        ```
        """))
    want = ["first command && second", "python -m pytest -q"]
    assert readme_quick_start(readme.read_text()) == want
    assert ci_quick_start(readme) == want
    readme.write_text("# x\n\n## Quick start\n\nno block\n\n## Next\n\n```bash\necho no\n```\n")
    assert ci_quick_start(readme) == []


def test_ci_treats_no_collected_test_as_failure():
    text = CI.read_text()
    assert "set -euo pipefail" in text
    assert re.search(r'if \[ "\$rc" -eq 5 \]; then\n\s+echo "[^"]*no test was collected[^"]*" >&2\n\s+exit 1', text)
    assert 'step "python -m pytest -q -m slow"' in text


def test_pyproject_metadata():
    meta = tomllib.loads((REPO / "pyproject.toml").read_text())
    p = meta["project"]
    assert p["scripts"] == {"neckjax": "neckjax.__main__:console_main"}
    assert p["license"] == "MIT" and "LICENSE" in p["license-files"]  # an SPDX expression
    assert (REPO / "LICENSE").read_text().startswith("MIT License")
    deps = {re.split(r"[<>=!~ \[]", d, maxsplit=1)[0]: d for d in p["dependencies"]}
    assert deps["numpy"].startswith("numpy>=2")  # np.trapezoid
    assert "docs" in p["optional-dependencies"] and "test" in p["optional-dependencies"]
    assert "--durations=15" in meta["tool"]["pytest"]["ini_options"]["addopts"]


def test_packaged_data():
    for name in ("DATA_DIR", "PARAMS_DIR", "COHORTS_DIR", "DEFAULT_COHORT_DIR", "EXAMPLES_DIR",
                 "MORTENSEN2018_DIR", "GEOMETRY_DIR"):
        assert getattr(resources, name).is_dir(), name
    for name in ("TABLE_S1_CSV", "DEFAULT_OSIM", "LIGAMENT_TABLES_CSV"):
        assert getattr(resources, name).is_file(), name
    assert resources.DATA_DIR == Path(neckjax.__file__).resolve().parent / "data"
    assert hashlib.sha256(resources.DEFAULT_OSIM.read_bytes()).hexdigest() == OSIM_SHA256
    notice = (resources.MORTENSEN2018_DIR / "LICENSE").read_text()
    assert notice.startswith("MIT") and "Permission is hereby granted, free of charge" in notice
    assert (resources.DEFAULT_COHORT_DIR / "cohort.json").is_file()
    assert (resources.COHORTS_DIR / "README.md").is_file()
    meshes = {p.name for p in resources.GEOMETRY_DIR.glob("*.vtp")}
    assert {"cerv1.vtp", "cerv6.vtp", "skull.vtp", "tlspine.vtp"} <= meshes
    assert {"posterior_impact", "sled_frontal"} <= set(resources.example_names())
    # every mesh the .osim names ships beside it
    named = set(re.findall(r"<mesh_file>\s*([^<\s]+)\s*</mesh_file>", resources.DEFAULT_OSIM.read_text()))
    assert named and named <= meshes


def test_no_module_reads_a_shared_folder():
    """Run-time code names no folder outside the package (the source tree's sibling ``shared``)."""
    for f in sorted((REPO / "neckjax").rglob("*.py")):
        text = f.read_text()
        assert not re.search(r"""["']shared["']""", text), f
        assert "parent.parent.parent" not in text, f


def test_import_is_light_and_names_resolve():
    code = "import sys, neckjax; print(sorted(m for m in ('jax', 'numpy', 'pandas') if m in sys.modules))"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "[]", (r.stdout, r.stderr)
    for name in neckjax.__all__:
        assert getattr(neckjax, name) is not None, name
    assert neckjax.load_model is neckjax.model.build.load_model
    assert neckjax.Options is neckjax.simulate.ode.Options
    assert callable(neckjax.simulate.ode.simulate)
    with pytest.raises(AttributeError):
        neckjax.no_such_name  # noqa: B018


FAKE_MAIN = """
import os, sys
import neckjax.cli.commands as cli


def fake_main(argv=None):
    devices = None
    if argv[0] in ("sweep", "study"):
        import jax  # JAX starts here, after the entry point had its say

        devices = jax.local_device_count()
    print(json.dumps({"argv": argv, "xla_flags": os.environ.get("XLA_FLAGS", ""), "devices": devices}))
    return 0


import json
cli.main = fake_main
sys.argv = ["neckjax", *ARGV]
"""


def _entry(how: str, argv: list[str]) -> dict:
    run = {"script": "import neckjax.__main__ as entry; entry.console_main()",
           "module": "import runpy; runpy.run_module('neckjax', run_name='__main__', alter_sys=True)"}[how]
    code = FAKE_MAIN.replace("ARGV", repr(argv)) + run
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("argv", [["study", "--out", "x"], ["simulate", "--example", "posterior_impact", "--out", "y"]])
def test_console_script_is_python_m_neckjax(argv):
    """The ``neckjax`` script and ``python -m neckjax`` pass the same arguments and set the same
    XLA flags before JAX starts (one CPU device per core for sweep and study; the compile level
    for every command)."""
    script, module = _entry("script", argv), _entry("module", argv)
    assert script == module
    assert script["argv"] == argv
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    sharded = argv[0] in ("sweep", "study") and cores >= 2
    if argv[0] == "study":
        assert script["devices"] == (cores if sharded else 1)
    assert (f"--xla_force_host_platform_device_count={cores}" in script["xla_flags"]) == sharded
    assert "--xla_backend_optimization_level=1" in script["xla_flags"].split()


def test_compile_level_is_kept_when_the_user_chose_one():
    from neckjax.__main__ import compile_level

    assert compile_level("") == "--xla_backend_optimization_level=1"
    assert compile_level("--xla_dump_to=x") == "--xla_dump_to=x --xla_backend_optimization_level=1"
    assert compile_level("--xla_backend_optimization_level=3") == "--xla_backend_optimization_level=3"


def test_import_osim_without_path_gives_the_packaged_tables(tmp_path, capsys):
    """``neckjax import-osim --out P`` reads the packaged .osim and writes the packaged tables
    byte for byte."""
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")  # Table S1's three inertias that break the triangle inequality
        assert main(["import-osim", "--out", str(tmp_path)]) == 0, capsys.readouterr().err
    from neckjax.core.outputs import MANIFEST

    written = sorted(p.name for p in tmp_path.iterdir() if p.name != MANIFEST)
    assert {"bodies.csv", "joints.csv", "coordinates.csv", "muscles.csv", "muscle_path_points.csv",
            "bushings.csv", "source.json"} <= set(written)
    for name in written:
        assert (tmp_path / name).read_bytes() == (resources.PARAMS_DIR / name).read_bytes(), name
    assert json.loads((tmp_path / "source.json").read_text())["sha256"] == OSIM_SHA256


def test_simulate_example_option(capsys, monkeypatch):
    """``simulate --example NAME`` reads the packaged scenario; it and a SCENARIO path exclude
    each other; an unknown name is refused naming the known ones; --help lists them."""
    import neckjax.simulate.scenario

    seen = []

    def stop(path):
        seen.append(Path(path))
        raise ValueError("stopped after reading the path")

    monkeypatch.setattr(neckjax.simulate.scenario, "read_scenarios", stop)
    assert main(["simulate", "--example", "posterior_impact", "--out", "unused"]) == 2
    assert seen == [resources.EXAMPLES_DIR / "posterior_impact.json"]
    capsys.readouterr()
    for argv in (["simulate", "x.json", "--example", "posterior_impact", "--out", "o"],
                 ["simulate", "--example", "no_such", "--out", "o"], ["simulate", "--out", "o"]):
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == 2, argv
    err = capsys.readouterr().err
    assert "not allowed with argument" in err and "invalid choice: 'no_such'" in err
    with pytest.raises(SystemExit):
        main(["simulate", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert all(n in out for n in resources.example_names())


@pytest.mark.slow
def test_wheel_holds_the_package_data_and_not_the_gpl_curves(tmp_path):
    """The built wheel ships neckjax/data/ (tables, cohort, examples, .osim, meshes, licence,
    Tables S2-S3) and not the repository's data/ folder."""
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", str(REPO), "--no-deps", "-w", str(tmp_path)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    (whl,) = tmp_path.glob("neckjax-*.whl")
    names = set(zipfile.ZipFile(whl).namelist())
    shipped = {f"neckjax/data/{p.relative_to(resources.DATA_DIR).as_posix()}"
               for p in resources.DATA_DIR.rglob("*") if p.is_file() and "__pycache__" not in p.parts}
    assert shipped <= names, sorted(shipped - names)[:5]
    assert "neckjax/forces/__init__.py" in names and "neckjax/params/resources.py" in names
    assert not [n for n in names if "mattucci2012" in n or n.startswith("data/")]
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names)  # neckjax's own licence
