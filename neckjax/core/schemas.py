"""Declarative inputs: the building blocks of the input formats' pydantic models, and one-line errors.

Every JSON input (a scenario, a sweep spec, ``--scale``) has one model (``neckjax.simulate.schemas``,
``neckjax.sweep.schemas``, ``neckjax.dynamics.torso.TorsoSpec``) built on :class:`Schema`: unknown
fields are refused, types are strict (no string -> number coercion, booleans are not numbers),
numbers are finite. :func:`validate` checks a value against one and turns the first error into one
``ValueError`` line, ``<where>: <field path>: <what was expected>, got <value>``.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, ClassVar, Union

from pydantic import (BaseModel, BeforeValidator, ConfigDict, Discriminator, Field, Tag, TypeAdapter,
                      ValidationError, model_validator)
from pydantic_core import PydanticCustomError

SCHEMA_KEY = "$schema"  # an editor's pointer to the JSON Schema, accepted and ignored at the top of an input


def _no_null_defaults(schema: dict) -> None:
    """An optional field without a default (absent: not given) shows no ``"default": null``; a
    docstring's line breaks are not kept in the description."""
    if "description" in schema:
        schema["description"] = " ".join(schema["description"].split())
    for p in schema.get("properties", {}).values():
        if "default" in p and p["default"] is None:
            del p["default"]


CONFIG = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False, json_schema_extra=_no_null_defaults)


class Schema(BaseModel):
    """An input object: unknown fields refused (naming the known ones), strict types, finite numbers."""

    model_config = CONFIG
    top_level: ClassVar[bool] = False  # a whole input file: accepts (and ignores) a "$schema" key

    @model_validator(mode="before")
    @classmethod
    def _known_fields(cls, data):
        if isinstance(data, dict):
            if cls.top_level and SCHEMA_KEY in data:
                data = {k: v for k, v in data.items() if k != SCHEMA_KEY}
            known = [f.alias or n for n, f in cls.model_fields.items()]
            for k in data:
                if k not in known:
                    raise PydanticCustomError("unknown_field", "unknown field; fields: {fields}",
                                              {"field": str(k), "fields": ", ".join(known)})
        return data


def _schema_key(schema: dict) -> None:
    _no_null_defaults(schema)
    schema["properties"] = {SCHEMA_KEY: {"type": "string", "description": "The JSON Schema this file follows "
                                         "(for editors; ignored)."}, **schema.get("properties", {})}


class TopLevel(Schema):
    """A :class:`Schema` of a whole input file: a ``"$schema"`` key is accepted and ignored."""

    model_config = ConfigDict(**{**CONFIG, "json_schema_extra": _schema_key})
    top_level: ClassVar[bool] = True


# --- field types ----------------------------------------------------------------------------------

Positive = Annotated[float, Field(gt=0)]
NonNegative = Annotated[float, Field(ge=0)]
PositiveInt = Annotated[int, Field(gt=0)]


def _as_list(v):
    """A tuple or an array (Python callers) as the JSON list it stands for."""
    if isinstance(v, tuple):
        return list(v)
    if hasattr(v, "tolist") and getattr(v, "ndim", 0) > 0:
        return v.tolist()
    return v


def expect_list(text: str, length: int | None = None):
    """A BeforeValidator refusing anything but a list (of ``length`` items) with ``must be <text>``
    (where pydantic would say only "a list" or give the length)."""

    def check(v):
        v = _as_list(v)
        if not isinstance(v, list) or length is not None and len(v) != length:
            raise PydanticCustomError("expected", "must be {text}", {"text": text})
        return v

    return BeforeValidator(check)


AsList = BeforeValidator(_as_list)
Vec3 = Annotated[list[float], Field(min_length=3, max_length=3), expect_list("[x, y, z]", 3)]
Numbers = Annotated[list[float], AsList]  # a JSON list of numbers (a tuple or an array from Python)
Rows = Annotated[list[Vec3], AsList]  # [[x, y, z], ...]
StrList = Annotated[list[str], expect_list("a list of strings")]


def either(expected: str, kind=None, **branches):
    """A union of ``branches`` (tag -> type) picked by ``kind(value)`` (a tag or None), by default the
    input's JSON type: ``str``, ``dict``, ``list``, ``number``, ``bool``. An input no branch takes gets
    ``must be <expected>``; one a branch takes gets that branch's errors only."""

    def json_type(v):
        if isinstance(v, bool):
            k = "bool"
        elif isinstance(v, (int, float)):
            k = "number"
        else:
            k = {str: "str", dict: "dict", list: "list"}.get(type(v))
        if k is None and isinstance(v, BaseModel):
            k = "dict"
        return k

    def tag(v):
        k = (kind or json_type)(v)
        return f"<{k}>" if k in branches else None

    members = tuple(Annotated[t, Tag(f"<{k}>")] for k, t in branches.items())
    return Annotated[Union[members], Discriminator(tag, custom_error_type="expected",  # noqa: UP007
                                                   custom_error_message=f"must be {expected}")]


# --- errors -------------------------------------------------------------------------------------

def plain(x, limit: int = 80) -> str:
    """A value for a message: plain numbers (no ``np.float64(...)``), strings quoted, long values cut."""
    if hasattr(x, "item") and getattr(x, "ndim", None) == 0:
        x = x.item()
    if isinstance(x, float):
        s = f"{x:g}" if math.isfinite(x) else str(x)
    else:
        s = repr(x)
    return s if len(s) <= limit else s[:limit - 3] + "..."


def field_path(loc) -> str:
    """``model.torso``, ``load.force[1][2]`` of a pydantic error location (union tags left out)."""
    out = ""
    for p in loc:
        if isinstance(p, int):
            out += f"[{p}]"
        elif not str(p).startswith("<"):
            out += f".{p}" if out else str(p)
    return out


def _bound(x) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


def expected(err: dict) -> str:
    """What a pydantic error says was expected, in a few words."""
    t, ctx = err["type"], err.get("ctx") or {}
    if t in ("expected", "unknown_field"):
        return err["msg"]
    if t == "missing":
        return "a required field is missing"
    if t == "literal_error":
        e = ctx.get("expected", "")
        return f"must be one of {e}" if " or " in e else f"must be {e}"
    if t == "greater_than":
        return "must be positive" if ctx.get("gt") == 0 else f"must be > {_bound(ctx.get('gt'))}"
    if t == "greater_than_equal":
        return "must not be negative" if ctx.get("ge") == 0 else f"must be >= {_bound(ctx.get('ge'))}"
    if t == "less_than":
        return f"must be < {_bound(ctx.get('lt'))}"
    if t == "less_than_equal":
        return f"must be <= {_bound(ctx.get('le'))}"
    if t in ("too_short", "too_long"):
        lo, hi = ctx.get("min_length"), ctx.get("max_length")
        if t == "too_short" and lo == 1:
            return "must not be empty"
        return f"must hold at least {lo} item(s)" if t == "too_short" else f"must hold at most {hi} item(s)"
    if t == "string_pattern_mismatch":
        return f"must match {ctx.get('pattern')}"
    words = {"float_type": "a number", "int_type": "an integer", "bool_type": "true or false",
             "string_type": "a string", "list_type": "a list", "dict_type": "an object", "model_type": "an object",
             "model_attributes_type": "an object", "finite_number": "a finite number",
             "int_from_float": "an integer"}
    if t in words:
        return f"must be {words[t]}"
    msg = err.get("msg", t)
    return msg[:1].lower() + msg[1:]


def one_line(e: ValidationError, where: str, path: str = "") -> str:
    """The first error of ``e`` as ``<where>: <field path>: <what was expected>, got <value>``."""
    err = e.errors(include_url=False)[0]
    loc = field_path(err["loc"])
    if err["type"] == "unknown_field":
        loc = ".".join(p for p in (loc, err["ctx"]["field"]) if p)
    loc = ".".join(p for p in (path, loc) if p) if not loc.startswith("[") else path + loc
    text = expected(err)
    if err["type"] not in ("missing", "unknown_field"):
        text += f", got {plain(err['input'])}"
    return f"{where}: {loc}: {text}" if loc else f"{where}: {text}"


def validate(schema, data: Any, where: str, path: str = ""):
    """``data`` checked against ``schema`` (a :class:`Schema` class or a TypeAdapter); the validated
    value. On bad input one ``ValueError`` line: ``<where>: <path>.<field>: <expected>, got <value>``."""
    try:
        if isinstance(schema, TypeAdapter):
            return schema.validate_python(data)
        return schema.model_validate(data)
    except ValidationError as e:
        raise ValueError(one_line(e, where, path)) from None


def adapter(tp) -> TypeAdapter:
    """A TypeAdapter of a plain type (not a model) with the inputs' strictness."""
    return TypeAdapter(tp, config=CONFIG)
