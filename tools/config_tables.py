"""Render docs/configs.md: one Markdown table per config dataclass of datagen, worldmodel, planners and quickstart.

    python tools/config_tables.py > docs/configs.md

Everything comes from the dataclasses themselves: field names, defaults (``default_factory`` evaluated), the type
annotation as written, and the meaning, which is the field's trailing ``# comment`` in the source (or the comment
line just above it). A field without a comment renders with an empty meaning, which tests/test_config_docs.py
rejects, and this script then exits with status 1 naming it. simcloth's configs are documented by hand in
docs/simcloth.md.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import io
import math
import sys
import textwrap
import tokenize
import types
import typing
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def groups() -> list[tuple[str, str, list[type]]]:
    """(heading, intro, classes) of every documented group; the first class of a group is its YAML top level."""
    from clothwm.quickstart import ModelRun, QuickstartConfig
    from datagen.config import DatagenConfig, GarmentConfig, PolicyConfig
    from planners.cem import CEMConfig
    from planners.config import EvalConfig, EvalSetConfig, VideoConfig
    from worldmodel.config import (
        DataConfig,
        DecoderConfig,
        EncoderConfig,
        ImageConfig,
        LossConfig,
        ModelConfig,
        OptimConfig,
        RewardConfig,
        RSSMConfig,
        TrainConfig,
        TSSMConfig,
        WorldModelConfig,
    )

    return [
        ("datagen (configs/datagen/*.yaml)",
         "A `configs/datagen/*.yaml` file is a `DatagenConfig` (`datagen run --config FILE`).",
         [DatagenConfig, GarmentConfig, PolicyConfig]),
        ("worldmodel (configs/worldmodel/*.yaml)",
         ("A `configs/worldmodel/*.yaml` file is a `WorldModelConfig` (`worldmodel train --config FILE`). "
          "`model.encoder`, `model.decoder` and `model.reward` default per `model.kind`: a section left out of the "
          "YAML takes that kind's defaults and a partial section is merged over them (`_with_kind_defaults` in "
          "`worldmodel/config.py`); the tables show the class defaults, and the kind-specific values that differ "
          "from them are listed under each table."),
         [WorldModelConfig, ModelConfig, ImageConfig, EncoderConfig, DecoderConfig, RSSMConfig, TSSMConfig,
          RewardConfig, LossConfig, OptimConfig, DataConfig, TrainConfig]),
        ("planners (configs/eval/*.yaml)",
         "A `configs/eval/*.yaml` file is an `EvalConfig` (`planners eval --config FILE`).",
         [EvalConfig, EvalSetConfig, VideoConfig, CEMConfig]),
        ("quickstart (configs/quickstart/*.yaml)",
         "A `configs/quickstart/*.yaml` file is a `QuickstartConfig` (`clothwm quickstart --config FILE`).",
         [QuickstartConfig, ModelRun]),
    ]


# --- reading the source --------------------------------------------------------------------------------------

def _comment_text(tok: str) -> str:
    return tok.lstrip("#").strip()


def field_sources(cls: type) -> dict[str, tuple[str, str]]:
    """field name -> (annotation as written, comment) from the class body's source."""
    src = textwrap.dedent(inspect.getsource(cls))
    tree = ast.parse(src)
    node = tree.body[0]
    assert isinstance(node, ast.ClassDef) and node.name == cls.__name__, cls
    lines = src.splitlines()
    trailing: dict[int, str] = {}
    own_line: dict[int, str] = {}
    for tok in tokenize.generate_tokens(io.StringIO(src).readline):
        if tok.type == tokenize.COMMENT:
            row, col = tok.start
            (trailing if lines[row - 1][:col].strip() else own_line)[row] = _comment_text(tok.string)
    out = {}
    for stmt in node.body:
        if not (isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name)):
            continue
        comment = trailing.get(stmt.lineno, "")
        if not comment:  # the comment block directly above the field
            above, row = [], stmt.lineno - 1
            while row in own_line:
                above.insert(0, own_line[row])
                row -= 1
            comment = " ".join(above)
        out[stmt.target.id] = (ast.get_source_segment(src, stmt.annotation), comment)
    return out


def class_doc(cls: type) -> str:
    """First line of the class's own docstring (not the signature dataclasses puts in ``__doc__``), or ''."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    doc = ast.get_docstring(tree.body[0])
    return _rst(doc.strip().splitlines()[0]) if doc else ""


def _rst(text: str) -> str:
    return text.replace("``", "`")


# --- rendering values ----------------------------------------------------------------------------------------

def _float(x: float) -> str:
    if math.isinf(x):
        return ".inf" if x > 0 else "-.inf"
    if math.isnan(x):
        return ".nan"
    r = repr(x)
    if "e" in r:  # YAML (PyYAML) floats need a dot in the mantissa and a signed exponent
        mant, exp = r.split("e")
        if "." not in mant:
            mant += ".0"
        r = f"{mant}e{int(exp):+d}"
    return r


def literal(value) -> str:
    """A YAML flow-style literal (true/false/null, lists, mappings; strings JSON-quoted)."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return _float(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(literal(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{literal(k)}: {literal(v)}" for k, v in value.items()) + "}"
    if dataclasses.is_dataclass(value):  # inside a container: the keys that differ from the class defaults
        return literal(_non_default(value))
    raise TypeError(f"cannot render {value!r}")


def _field_default(f: dataclasses.Field):
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def _non_default(obj) -> dict:
    out = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if _field_default(f) is dataclasses.MISSING or v != _field_default(f):
            out[f.name] = v
    return out


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def _code(text: str) -> str:
    return f"`{_cell(text)}`"


def default_cell(f: dataclasses.Field) -> str:
    d = _field_default(f)
    if d is dataclasses.MISSING:
        return "required"
    if dataclasses.is_dataclass(d):
        return f"see `{type(d).__name__}`"
    return _code(literal(d))


# --- key paths and kind defaults -----------------------------------------------------------------------------

def _dataclass_in(tp):
    """(dataclass, how it is nested) for a field type holding config dataclasses, else None."""
    if dataclasses.is_dataclass(tp):
        return tp, "."
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        for a in args:
            if dataclasses.is_dataclass(a):
                return a, "."
    if origin in (tuple, list) and args and dataclasses.is_dataclass(args[0]):
        return args[0], "[]"
    if origin is dict and len(args) == 2 and dataclasses.is_dataclass(args[1]):
        return args[1], "{}"
    return None


def key_paths(root: type) -> dict[type, str]:
    """Where each nested config class sits in the YAML of ``root`` (a readable key path)."""
    keys: dict[type, str] = {root: ""}
    paths: dict[type, str] = {root: ""}
    todo = [root]
    while todo:
        cls = todo.pop(0)
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            found = _dataclass_in(hints[f.name])
            if not found or found[0] in keys:
                continue
            sub, how = found
            key = f"{keys[cls]}.{f.name}".lstrip(".")
            keys[sub] = key if how == "." else f"{key}[]" if how == "[]" else f"{key}.NAME"
            paths[sub] = {".": f"`{key}.*`", "[]": f"each item of `{key}`", "{}": f"each value of `{key}`"}[how]
            todo.append(sub)
    return paths


def _kind_defaults() -> dict[type, list[str]]:
    """Lines listing, per model kind, the defaults that differ from the class defaults (worldmodel only)."""
    from worldmodel.config import _DEFAULTS

    out: dict[type, list[str]] = {}
    for kind, sections in _DEFAULTS.items():
        for key, value in sections.items():
            cls = type(value)
            diff = _non_default(value)
            items = ", ".join(f"`{k}: {literal(v)}`" for k, v in diff.items())
            text = f"defaults to {items}, the rest as in the table" if diff else "takes the table's defaults"
            out.setdefault(cls, []).append(f"- `model.kind: {kind}`: `model.{key}` {text}")
    return out


# --- the document ----------------------------------------------------------------------------------------------

HEADER = """\
# Config reference

Generated by `python tools/config_tables.py > docs/configs.md` from the config dataclasses and the comments on
their fields; do not edit it by hand (tests/test_config_docs.py checks it is current). Every key can be overridden
on a command line with `--set a.b=value` (the value is parsed as YAML, e.g. `--set 'model.image.inputs=[rgb]'`).
simcloth's configs (the `sim` mappings below) are documented in [simcloth.md](simcloth.md#configuration-reference).
"""


def missing_meanings() -> list[str]:
    """``Class.field`` of every field without a comment."""
    return [f"{cls.__name__}.{name}" for _, _, classes in groups() for cls in classes
            for name, (_, comment) in field_sources(cls).items() if not comment]


def render() -> str:
    parts = [HEADER]
    kinds = _kind_defaults()
    for heading, intro, classes in groups():
        parts.append(f"## {heading}\n\n{textwrap.fill(intro, 115, break_on_hyphens=False)}\n")
        paths = key_paths(classes[0])
        for cls in classes:
            where = paths.get(cls)
            title = f"### `{cls.__name__}`" + (" (top level)" if where == "" else f" ({where})" if where else "")
            block = [title, ""]
            doc = class_doc(cls)
            if doc:
                block += [doc, ""]
            block += ["| field | default | type | meaning |", "|---|---|---|---|"]
            src = field_sources(cls)
            for f in dataclasses.fields(cls):
                annotation, comment = src[f.name]
                block.append(f"| `{f.name}` | {default_cell(f)} | {_code(annotation)} | {_cell(_rst(comment))} |")
            if cls in kinds:
                block += [""] + kinds[cls]
            parts.append("\n".join(block) + "\n")
    return "\n".join(parts)


def main() -> int:
    sys.stdout.write(render())
    missing = missing_meanings()
    if missing:
        print(f"fields without a comment (add one in the source): {', '.join(missing)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
