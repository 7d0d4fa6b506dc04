"""Write the JSON Schemas of the input formats into docs/schemas/ (from the pydantic models).

    python scripts/export_schemas.py           # write docs/schemas/*.schema.json
    python scripts/export_schemas.py --check   # exit 1 if a committed file differs
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

DOCS = Path(__file__).resolve().parents[1] / "docs" / "schemas"


def schemas() -> dict[str, dict]:
    """File name -> JSON Schema of each input format."""
    from neckjax.simulate.schemas import scenario_file_schema
    from neckjax.sweep.schemas import sweep_spec_schema

    return {"scenario.schema.json": scenario_file_schema(), "sweep-spec.schema.json": sweep_spec_schema()}


def render(schema: dict) -> str:
    return json.dumps(schema, indent=2, ensure_ascii=False) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--check", action="store_true", help="compare with the committed files instead of writing")
    p.add_argument("--out", type=Path, default=DOCS, help="output directory (default docs/schemas)")
    args = p.parse_args(argv)
    stale = []
    for name, schema in schemas().items():
        path = args.out / name
        text = render(schema)
        if args.check:
            if not path.is_file() or path.read_text() != text:
                stale.append(name)
            continue
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
        print(f"wrote {path}")
    if stale:
        print(f"out of date: {', '.join(stale)} (run python scripts/export_schemas.py)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
