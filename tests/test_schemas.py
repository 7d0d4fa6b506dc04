"""Declarative inputs (neckjax.core.schemas): the exported JSON Schemas are the models', the packaged
and test inputs validate, and bad inputs give one line naming the field. Nothing here simulates."""

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from neckjax.core.schemas import validate
from neckjax.dynamics.torso import build_torso_motion
from neckjax.simulate.scenario import parse_scale
from neckjax.simulate.schemas import SCENARIO_FILE, Scenario, scenario_file_schema
from neckjax.sweep.schemas import SweepSpec, sweep_spec_schema
from neckjax.sweep.spec import check_spec

ROOT = Path(__file__).resolve().parents[1]
SCHEMAS = ROOT / "docs" / "schemas"
EXAMPLES = sorted((ROOT / "neckjax" / "data" / "examples").glob("*.json"))
TEST_SCENARIOS = sorted((ROOT / "tests" / "data").glob("*/*.json"))


def _doc_block(heading: str) -> dict:
    """The first JSON code block after ``## heading`` in docs/formats.md."""
    text = (ROOT / "docs" / "formats.md").read_text()
    section = text.split(f"## {heading}\n", 1)[1]
    return json.loads(re.search(r"```json\n(.*?)```", section, re.S).group(1))


def test_committed_schemas_are_the_models():
    assert json.loads((SCHEMAS / "scenario.schema.json").read_text()) == scenario_file_schema()
    assert json.loads((SCHEMAS / "sweep-spec.schema.json").read_text()) == sweep_spec_schema()
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "export_schemas.py"), "--check"],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr


def test_schemas_are_self_documenting():
    """Every field of every object in the exported schemas has a description."""
    for name in ("scenario.schema.json", "sweep-spec.schema.json"):
        schema = json.loads((SCHEMAS / name).read_text())
        for model, d in schema["$defs"].items():
            assert d.get("additionalProperties") is False, (name, model)
            for field, p in d["properties"].items():
                assert p.get("description"), (name, model, field)


@pytest.mark.parametrize("path", EXAMPLES + TEST_SCENARIOS, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_packaged_and_test_scenarios_validate(path):
    assert EXAMPLES and TEST_SCENARIOS
    data = json.loads(path.read_text())
    SCENARIO_FILE.validate_python(data)
    jsonschema = pytest.importorskip("jsonschema")
    jsonschema.validate(data, scenario_file_schema())


def test_documented_examples_validate():
    scenario, sweep = _doc_block("Scenarios"), _doc_block("Sweep spec")
    validate(Scenario, scenario, "formats.md")
    check_spec(sweep, "formats.md")
    check_spec({"scenarios": [scenario], "scale": {"list": [{"m_rate": 0.5}]}}, "formats.md")
    jsonschema = pytest.importorskip("jsonschema")
    jsonschema.validate(scenario, scenario_file_schema())
    jsonschema.validate(sweep, sweep_spec_schema())


def test_schema_key_is_accepted_and_ignored():
    s = {"$schema": "../docs/schemas/scenario.schema.json", "t_end": 0.1}
    assert validate(Scenario, s, "s.json").t_end == 0.1
    spec = {"$schema": "sweep-spec.schema.json", "cohort": "default"}
    assert validate(SweepSpec, spec, "spec.json").cohort == "default"
    check_spec(spec, "spec.json")
    from neckjax.sweep.spec import spec_hash

    assert spec_hash(spec) == spec_hash({"cohort": "default"})
    with pytest.raises(ValueError, match=r"s.json: load.\$schema: unknown field"):
        validate(Scenario, {"load": {"$schema": "x"}}, "s.json")  # only at the top of a file


SCENARIO_ERRORS = [
    ({"t_end": "0.3"}, "t_end: must be a number, got '0.3'"),
    ({"t_end": True}, "t_end: must be a number, got True"),
    ({"t_end": 0}, "t_end: must be positive, got 0"),
    ({"output_dt": float("inf")}, "output_dt: must be a finite number, got inf"),
    ({"modle": {}}, "modle: unknown field; fields: name, model, activation"),
    ({"model": {"muscles": "elastic"}}, "model.muscles: must be one of 'none', 'rigid' or 'compliant', got 'elastic'"),
    ({"model": {"gravity": 1}}, "model.gravity: must be true or false, got 1"),
    ({"model": {"fiber_damping": -1.0}}, "model.fiber_damping: must not be negative, got -1"),
    ({"model": {"log_base": 2}}, "model.log_base: must be one of 'e' or 10, got 2"),
    ({"model": []}, "model: must be an object, got []"),
    ({"activation": {"SCM": -0.1}}, "activation.SCM: must not be negative, got -0.1"),
    ({"activation": {"SCM": 1.5}}, "activation.SCM: must be <= 1, got 1.5"),
    ({"initial": {"pitch2": "0.1"}}, "initial.pitch2: must be a number, got '0.1'"),
    ({"locked": "roll2"}, "locked: must be a list of strings, got 'roll2'"),
    ({"locked": ["roll2", 3]}, "locked[1]: must be a string, got 3"),
    ({"load": {"t": [0.0, "x"], "force": [[0, 0, 0]] * 2}}, "load.t[1]: must be a number, got 'x'"),
    ({"load": {"t": [0.0], "force": [[0, 0]]}}, "load.force[0]: must be [x, y, z], got [0, 0]"),
    ({"load": {"point": "centre"}}, "load.point: must be 'com', got 'centre'"),
    ({"load": {"point": 3}}, "load.point: must be \"com\" or [x, y, z], got 3"),
    ({"load": {"frame": "torso"}}, "load.frame: must be one of 'ground' or 'body', got 'torso'"),
    ({"load": {"t": []}}, "load.t: must not be empty, got []"),
    ({"scale": {"m_rate": 0}}, "scale.m_rate: must be positive, got 0"),
    ({"solver": "euler"}, "solver: must be one of 'tsit5'"),
    ({"solver": {"max_steps": 10.5}}, "solver.max_steps: must be an integer, got 10.5"),
    ({"solver": {"rtol": 0}}, "solver.rtol: must be positive, got 0"),
    ({"solver": {"tol": 1e-6}}, "solver.tol: unknown field; fields: name, rtol, atol, max_steps, pcoeff, icoeff"),
    ({"solver": 3}, "solver: must be a solver name or an object {name, rtol, atol, max_steps, pcoeff, icoeff, load_breakpoints}, got 3"),
    ({"torso": {"t": [0.0], "jerk": [[0, 0, 0]]}}, "torso.jerk: unknown field; fields: t, acceleration"),
    ({"torso": {"rotation": [[0, 0, 0]]}}, "torso.t: a required field is missing"),
    ({"torso": {"t": [0.0], "units": {"angle": "grad"}}},
     "torso.units.angle: must be one of 'rad' or 'deg', got 'grad'"),
    ({"torso": {"t": [0.0], "rotation": [[0, 0, float("nan")]]}},
     "torso.rotation[0][2]: must be a finite number, got nan"),
    ({"torso": {"t": [0.0], "point": [0, 0.3]}}, "torso.point: must be [x, y, z], got [0, 0.3]"),
    ("posterior", "must be an object, got 'posterior'"),
]


@pytest.mark.parametrize("spec, message", SCENARIO_ERRORS)
def test_bad_scenarios_give_one_line_naming_the_field(spec, message):
    with pytest.raises(ValueError) as e:
        validate(Scenario, spec, "scenario.json")
    text = str(e.value)
    assert text.startswith("scenario.json: ") and message in text and "\n" not in text, text
    assert "np.float64" not in text and "Input should" not in text, text


def test_build_scenario_and_torso_use_the_schema(model):
    """The same lines from build_scenario (its `where` first), and from build_torso_motion alone."""
    from neckjax.simulate.scenario import build_scenario

    with pytest.raises(ValueError, match=r"^runs.json\[2\]: model.ligaments: must be true or false, got 'yes'$"):
        build_scenario(model, {"model": {"ligaments": "yes"}}, "runs.json[2]")
    with pytest.raises(ValueError, match=r"^scenario: torso.axes: must be one of 'model', "):
        build_torso_motion({"t": [0.0], "axes": "xyz"})
    # a tuple or an array from Python is the list it stands for
    sc, _, _ = build_scenario(model, {"load": {"t": np.array([0.0, 0.01]), "force": np.zeros((2, 3))},
                                      "torso": {"t": (0.0, 0.01), "rotation": np.zeros((2, 3))}})
    assert sc.load_t.shape == (2,) and sc.torso.t.shape == (2,)


SPEC_ERRORS = [
    ({"cohort": "default", "chunk": 0}, "chunk: must be positive, got 0"),
    ({"cohort": "default", "chunk": "4"}, "chunk: must be 'auto', got '4'"),
    ({"cohort": "default", "lanes": True}, "lanes: must be a positive integer or \"auto\", got True"),
    ({"cohort": "default", "impulses": "yes"}, "impulses: must be true or false, got 'yes'"),
    ({"cohort": "default", "t_end": -1}, "t_end: must be positive, got -1"),
    ({"cohort": "default", "muscles": "stiff"}, "muscles: must be one of 'none', 'rigid' or 'compliant', got 'stiff'"),
    ({"cohort": "default", "strength_reference": "own"}, "strength_reference: must be one of 'paper' or 'model'"),
    ({"cohort": "default", "subjects": "SYN01"}, "subjects: must be a list of strings, got 'SYN01'"),
    ({"cohort": "default", "subjects": []}, "subjects: must not be empty, got []"),
    ({"cohort": "default", "conditions": ["sideways"]}, "conditions[0]: must be one of 'extension_relaxed'"),
    ({"cohort": 3}, "cohort: must be a string, got 3"),
    ({"cohort": "default", "scale": {"grid": {"m_rate": [1.0, -2.0]}}},
     "scale.grid.m_rate[1]: must be positive, got -2"),
    ({"cohort": "default", "scale": {"list": []}}, "scale.list: must not be empty, got []"),
    ({"cohort": "default", "scale": {"grid": {}, "list": []}}, "scale: must be {\"grid\": {key: [factors]}} or"),
    ({"cohort": "default", "solver": {"name": "rk4"}}, "solver.name: must be one of 'tsit5'"),
    ({"scenarios": [{"t_end": "1"}]}, "scenarios[0].t_end: must be a number, got '1'"),
    ({"scenarios": [{"load": {"bdy": "skull"}}]}, "scenarios[0].load.bdy: unknown field; fields: body, point"),
    ({"scenarios": "a.json"}, "scenarios: must be a list, got 'a.json'"),
    ({"cohort": "default", "chunks": 4}, "chunks: unknown field; fields: cohort, subjects"),
    ([{"cohort": "default"}], "must be an object, got [{'cohort': 'default'}]"),
]


@pytest.mark.parametrize("spec, message", SPEC_ERRORS)
def test_bad_sweep_specs_give_one_line_naming_the_field(spec, message):
    with pytest.raises(ValueError) as e:
        check_spec(spec, "spec.json")
    text = str(e.value)
    assert text.startswith("spec.json: ") and message in text and "\n" not in text, text


@pytest.mark.parametrize("text, message", [
    ('{"m_rate": 0}', "--scale: m_rate: must be positive, got 0"),
    ('{"m_rate": "2"}', "--scale: m_rate: must be a number, got '2'"),
    ('{"m_rate": false}', "--scale: m_rate: must be a number, got False"),
    ('[0.5]', "--scale: must be an object, got [0.5]"),
])
def test_bad_scale_arguments(text, message):
    from neckjax.core.errors import CommandError

    with pytest.raises(CommandError) as e:
        parse_scale(text)
    assert str(e.value) == message


def test_scale_argument_ignores_a_fits_loss(tmp_path):
    f = tmp_path / "fitted.json"
    f.write_text(json.dumps({"m_rate": 0.07, "E_lin:ALL": 2, "loss": 0.0}))
    assert parse_scale(str(f)) == {"m_rate": 0.07, "E_lin:ALL": 2.0}
    from neckjax.opensim.export import parse_scale as export_scale

    assert export_scale(str(f)) == {"m_rate": 0.07, "E_lin:ALL": 2.0}
    with pytest.raises(ValueError, match=r"^--scale: F0: must be positive, got -1$"):
        export_scale('{"F0": -1}')
