"""The formats documented in ``docs/`` are the code's own (issue 19, item 4).

The format docs carry machine-checkable tables; this test parses them and compares them with
the code:

* the log format: ``FORMAT``, ``QUATERNION_TOLERANCE``, ``WHEEL_COLUMN_PREFIXES`` and
  ``RUN_STATUSES`` (the *Constants* table), ``REQUIRED_COLUMNS`` and
  ``OPTIONAL_COLUMN_PATTERNS`` in order (the column tables) of :mod:`symslide.io.log`, and
  the *Metadata keys* table against the reader itself: a key marked required must be refused
  when missing, every documented key must be refused with a wrong-typed value (so the reader
  does check it), and every key of the embedded log's metadata and of the geometry block the
  reader knows must be documented;
* the scenario format: one table per section of :data:`symslide.sim.scenario.SECTIONS`
  (``key | type | default | unit | meaning``) with exactly that section's keys, each type and
  default equal to :func:`code_cells`'s rendering of the code, and the presets table equal to
  ``PRESET_NAMES`` with each preset's own description; the complete example loads;
* the campaign spec (``docs/campaign-format.md``): the ``[campaign]`` keys
  (``symslide.campaign.CAMPAIGN_KEYS``) and the parameter shortcuts (``PARAMETERS``); the
  rosbag mapping (``docs/rosbag-mapping.md``): every section and key of
  ``symslide.io.rosbag.SECTIONS`` (key sets only: those modules keep no types or defaults).

Every failure says which key and what to write. ``python tests/test_docs_format.py`` prints the
``type`` and ``default`` cells the code implies, one row per key, for whoever edits the docs.

:func:`code_cells` reads the shapes from ``symslide.sim.scenario.field_shapes()`` and
``NUMERIC_SECTIONS``, the defaults from the
dataclasses (Vehicle, ContactParams, PushSlideReference, Gains) and, for the keys the loader
and the closed loop read out of a section's table, from the literal defaults of their
``.get(key, default)`` / ``.pop(key, default)`` calls (parsed with :mod:`ast` from
:data:`LOADER_MODULES`).
"""

from __future__ import annotations

import ast
import functools
import json
import math
import re
import sys
from dataclasses import MISSING, fields
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import pytest

from symslide import campaign
from symslide import data as embedded
from symslide.control.gains import Gains
from symslide.geometry import GeometryError, preset
from symslide.io import log as logformat
from symslide.io import rosbag
from symslide.sim import scenario as scenario_module
from symslide.sim.contact import ContactParams
from symslide.sim.reference import PushSlideReference
from symslide.vocabulary import Vehicle

__all__ = ["code_cells", "markdown_tables", "log_doc_problems", "scenario_doc_problems", "key_set_problems",
           "campaign_doc_problems"]

REPO = Path(__file__).resolve().parents[1]
LOG_DOC = REPO / "docs" / "log-format.md"
SCENARIO_DOC = REPO / "docs" / "scenario-format.md"
CAMPAIGN_DOC = REPO / "docs" / "campaign-format.md"
MAPPING_DOC = REPO / "docs" / "rosbag-mapping.md"

#: Where the defaults of the keys without a dataclass field are: the loader and the closed
#: loop's blocks (``build_plant_side``, the uncertainty), which read them from the tables.
LOADER_MODULES = (REPO / "symslide" / "sim" / "scenario.py", REPO / "symslide" / "loop" / "python.py")

#: Sections whose keys are the fields of a dataclass (whose defaults are the defaults).
DATACLASSES: dict[str, type] = {"vehicle": Vehicle, "contact": ContactParams, "reference": PushSlideReference,
                                "controller": Gains}

#: The loader's shape rules (``field_shapes``) in the words of the docs.
TYPE_WORDS = {"scalar": "number", "int": "integer", "str": "string", "list": "list of numbers",
              "scalar-or-list": "number or list of numbers", "3x3": "3x3 matrix"}

#: Defaults that are computed, not literal, in the words of the docs.
COMPUTED_DEFAULTS = {"Path(source).stem": "(file name)"}


# --- markdown ---------------------------------------------------------------------------------


def _cells(line: str) -> list[str]:
    inner = line.strip().removeprefix("|").removesuffix("|")
    return [cell.strip().replace("\\|", "|") for cell in re.split(r"(?<!\\)\|", inner)]


def markdown_tables(text: str) -> Iterator[tuple[str, list[dict[str, str]]]]:
    """Yield ``(heading, rows)`` for every table; each row maps the lower-cased header to its cell.

    ``heading`` is the text of the nearest heading above the table (without the ``#``); fenced
    code blocks are skipped (a TOML comment is no heading).
    """
    lines = re.sub(r"^```.*?^```", "", text, flags=re.S | re.M).splitlines()
    heading = ""
    i = 0
    while i < len(lines):
        line = lines[i]
        if line.startswith("#"):
            heading = line.lstrip("#").strip()
        is_table = (line.lstrip().startswith("|") and i + 1 < len(lines)
                    and re.fullmatch(r"\s*\|?\s*:?-{3,}.*", lines[i + 1]) is not None)
        if not is_table:
            i += 1
            continue
        header = [h.lower() for h in _cells(line)]
        rows = []
        i += 2
        while i < len(lines) and lines[i].lstrip().startswith("|"):
            rows.append(dict(zip(header, _cells(lines[i]))))
            i += 1
        yield heading, rows


def _code_spans(cell: str) -> list[str]:
    return re.findall(r"`([^`]*)`", cell)


def _plain(cell: str) -> str:
    """A cell without its backticks (``"`1.0`"`` -> ``"1.0"``)."""
    return cell.replace("`", "").strip()


# --- rendering the code's values --------------------------------------------------------------


def render(value: Any) -> str:
    """A value as the docs write it: TOML-like (``"x"``, ``[1.0, 2.0]``, ``inf``, ``none``)."""
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if value is None:
        return "none"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, float) and math.isinf(value):
        return "inf" if value > 0 else "-inf"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(render(v) for v in value) + "]"
    return repr(value)


def _section_of(node: ast.expr, names: dict[str, str]) -> str | None:
    """The scenario section a table expression holds: ``sc.actuator``, ``dict(raw.get("x", {}))``."""
    sections = scenario_module.SECTIONS
    if isinstance(node, ast.Attribute) and node.attr in sections:
        return node.attr
    if isinstance(node, ast.Name):
        return names.get(node.id)
    if isinstance(node, ast.Call):
        func = node.func
        if isinstance(func, ast.Name) and func.id == "dict" and len(node.args) == 1:
            return _section_of(node.args[0], names)
        if (isinstance(func, ast.Attribute) and func.attr == "get" and node.args
                and isinstance(node.args[0], ast.Constant) and node.args[0].value in sections):
            return str(node.args[0].value)
    return None


def _bind_tables(tree: ast.AST, names: dict[str, str]) -> dict[str, str]:
    """``names`` plus the names ``tree`` binds to a section's table (``a = sc.actuator``)."""
    names = dict(names)
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name):
            section = _section_of(node.value, names)
            if section is not None:
                names[node.targets[0].id] = section
    return names


def _function_names(function: ast.FunctionDef, module_names: dict[str, str]) -> dict[str, str]:
    """The module's table names, plus ``_surface(raw, ...)``: a ``_<section>`` function's first argument."""
    names = dict(module_names)
    section = function.name.removeprefix("_")
    if section in scenario_module.SECTIONS and function.args.args:
        names[function.args.args[0].arg] = section
    return _bind_tables(function, names)


def _default_text(node: ast.expr, source: str) -> str:
    """A default expression rendered as the docs write it."""
    text = ast.get_source_segment(source, node) or ""
    if text in COMPUTED_DEFAULTS:
        return COMPUTED_DEFAULTS[text]
    if isinstance(node, ast.IfExp):
        return f"{_default_text(node.body, source)} / {_default_text(node.orelse, source)}"
    value = _value(node)
    return f"(computed: {text})" if value is MISSING else render(value)


def _value(node: ast.expr) -> Any:
    """A default's value: a literal, ``inf`` or ``np.zeros(n)`` (MISSING: something else)."""
    try:
        return ast.literal_eval(node)
    except ValueError:
        pass
    if isinstance(node, ast.Name) and node.id == "inf":
        return math.inf
    if (isinstance(node, ast.Call) and ast.unparse(node.func) == "np.zeros" and len(node.args) == 1
            and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, int)):
        return [0.0] * node.args[0].value
    return MISSING


def loader_reads() -> dict[tuple[str, str], list[str | None]]:
    """Per (section, key), the defaults its readers give, in source order.

    ``None`` stands for a ``.get(key)`` without a default, ``"(required)"`` for ``table[key]``.
    """
    reads: dict[tuple[str, str], list[str | None]] = {}
    for path in LOADER_MODULES:
        source = path.read_text(encoding="utf-8")
        tree = ast.parse(source)
        module_names = _bind_tables(tree, {})
        for function in (n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef)):
            names = _function_names(function, module_names)
            for node in ast.walk(function):
                read = _read(node, names, source)
                if read is not None:
                    reads.setdefault(read[0], []).append(read[1])
    return reads


def _read(node: ast.AST, names: dict[str, str], source: str) -> tuple[tuple[str, str], str | None] | None:
    """``((section, key), default)`` if ``node`` reads a key of a section's table, else None."""
    if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr in ("get", "pop"):
        table, args = node.func.value, list(node.args)
    elif isinstance(node, ast.Subscript):
        table, args = node.value, [node.slice]
    else:
        return None
    section = _section_of(table, names) if isinstance(table, ast.Name) else None
    if section is None or not args or not isinstance(args[0], ast.Constant):
        return None
    key = args[0].value
    if key not in scenario_module.SECTIONS[section]:
        return None
    if isinstance(node, ast.Subscript):
        return (section, str(key)), "(required)"
    return (section, str(key)), _default_text(args[1], source) if len(args) > 1 else None


def _loader_default(section: str, key: str, reads: dict[tuple[str, str], list[str | None]]) -> str:
    found = reads.get((section, key), [])
    given = list(dict.fromkeys(d for d in found if d is not None and d != "(required)"))
    if given:
        return " / ".join(given)
    if section == "geometry":  # the other geometry keys are merged over the preset's
        return "(preset)"
    if None in found:
        return "none"
    return "(required)" if found else "(unread)"


def _type_word(rule: Any, default: Any) -> str | None:
    integer = isinstance(default, int) and not isinstance(default, bool)
    if rule in ("scalar", "scalar-or-list") and integer:
        return "integer"
    if isinstance(rule, int) and not isinstance(rule, bool):
        return f"list of {rule} numbers"
    if rule is not None:
        return TYPE_WORDS[rule]
    if isinstance(default, str):
        return "string"
    if integer:
        return "integer"
    if isinstance(default, tuple) and default and all(isinstance(v, str) for v in default):
        return "list of strings"
    return None  # the code declares no shape: the docs' word is not checked


def _literal(text: str) -> Any:
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return None


@functools.cache
def code_cells() -> dict[tuple[str, str], tuple[str | None, str]]:
    """Per (section, key) of ``SECTIONS``: the ``type`` cell (None: not checked) and the ``default`` cell.

    Cached: treat the result as read-only.
    """
    shapes = scenario_module.field_shapes()
    reads = loader_reads()
    cells: dict[tuple[str, str], tuple[str | None, str]] = {}
    for section, keys in scenario_module.SECTIONS.items():
        own = {f.name: f for f in fields(DATACLASSES[section])} if section in DATACLASSES else {}
        for key in sorted(keys):
            field = own.get(key)
            if field is not None and field.default is not MISSING:
                value = field.default
                default = render(value)
            else:
                default = _loader_default(section, key, reads)
                value = _literal(default.split(" / ")[0])
            rule = shapes.get((section, key))
            if rule is None and section in scenario_module.NUMERIC_SECTIONS:
                rule = "scalar-or-list"
            cells[(section, key)] = (_type_word(rule, value), default)
    return cells


# --- the scenario format ----------------------------------------------------------------------


def _section_tables(text: str) -> dict[str, list[dict[str, str]]]:
    tables: dict[str, list[dict[str, str]]] = {}
    for heading, rows in markdown_tables(text):
        if rows and "key" in rows[0]:
            for section in re.findall(r"`\[(\w+)\]`", heading):  # "`[cmd]`, `[est]`": one table for both
                tables.setdefault(section, []).extend(rows)
    return tables


def _row_problems(section: str, row: dict[str, str], expected: tuple[str | None, str]) -> list[str]:
    key = _plain(row.get("key", ""))
    type_word, default = expected
    problems = []
    if type_word is not None and _plain(row.get("type", "")) != type_word:
        problems.append(f"[{section}] {key}: type is {row.get('type')!r}; the code's is: write `{type_word}`")
    if type_word is None and not row.get("type"):
        problems.append(f"[{section}] {key}: the type cell is empty")
    if _plain(row.get("default", "")) != default:
        problems.append(f"[{section}] {key}: default is {row.get('default')!r}; the code's is: write `{default}`")
    if not row.get("meaning"):
        problems.append(f"[{section}] {key}: the meaning cell is empty")
    return problems


def scenario_doc_problems(text: str) -> list[str]:
    """What a scenario-format doc gets wrong against the code, one line per problem (empty: none)."""
    cells = code_cells()
    tables = _section_tables(text)
    problems = []
    for section, keys in scenario_module.SECTIONS.items():
        if section not in tables:
            problems.append(f"[{section}]: no table; add a heading containing `[{section}]` and a table "
                            f"`key | type | default | unit | meaning`")
            continue
        seen: set[str] = set()
        for row in tables[section]:
            key = _plain(row.get("key", ""))
            if key in seen:
                problems.append(f"[{section}] {key}: documented twice")
            seen.add(key)
            if key not in keys:
                problems.append(f"[{section}] {key}: not a key of SECTIONS[{section!r}]: remove the row")
                continue
            problems.extend(_row_problems(section, row, cells[(section, key)]))
        for key in sorted(keys - seen):
            type_word, default = cells[(section, key)]
            problems.append(f"[{section}] {key}: not documented; add the row "
                            f"| `{key}` | {type_word or 'TYPE'} | `{default}` | UNIT | MEANING |")
    problems.extend(f"[{section}]: not a section of SECTIONS: remove its table"
                    for section in sorted(set(tables) - set(scenario_module.SECTIONS)))
    problems.extend(_preset_problems(text))
    return problems


def _preset_problems(text: str) -> list[str]:
    rows = [row for heading, rows in markdown_tables(text) if heading.lower().startswith("presets")
            for row in rows]
    documented = {_plain(row.get("preset", "")): row for row in rows}
    problems = [f"presets: {name}: not a preset (PRESET_NAMES): remove the row"
                for name in sorted(set(documented) - set(scenario_module.PRESET_NAMES))]
    for name in scenario_module.PRESET_NAMES:
        if name not in documented:
            problems.append(f"presets: {name}: not documented; add a row to the Presets table")
            continue
        description = _preset_description(name)
        if _plain(documented[name].get("description", "")) != description:
            problems.append(f"presets: {name}: write the preset's own description: {description}")
    return problems


@functools.cache
def _preset_description(name: str) -> str:
    return scenario_module.load_scenario(name).description


# --- key sets: the campaign spec and the rosbag mapping ------------------------------------------


def key_set_problems(doc: str, text: str, expected: dict[str, set[str]]) -> list[str]:
    """Whether ``text`` has one ``key`` table per section of ``expected``, with exactly its keys."""
    tables = _section_tables(text)
    problems = [f"{doc} [{section}]: not a section of the code's: remove its table"
                for section in sorted(set(tables) - set(expected))]
    for section, keys in expected.items():
        documented = [_plain(row.get("key", "")) for row in tables.get(section, [])]
        problems.extend(f"{doc} [{section}] {key}: not documented; add the row | `{key}` | DEFAULT | MEANING |"
                        for key in sorted(keys - set(documented)))
        problems.extend(f"{doc} [{section}] {key}: not a key of the code's: remove the row"
                        for key in sorted(set(documented) - keys))
        problems.extend(f"{doc} [{section}] {key}: documented twice"
                        for key in sorted({k for k in documented if documented.count(k) > 1}))
    return problems


def campaign_doc_problems(text: str) -> list[str]:
    """The ``[campaign]`` keys (``CAMPAIGN_KEYS``) and the shortcuts (``PARAMETERS``) of the campaign doc."""
    problems = key_set_problems("campaign", text, {"campaign": set(campaign.CAMPAIGN_KEYS)})
    rows = {_plain(row.get("parameter", "")): _code_spans(row.get("sets", ""))
            for row in _table(text, "Parameter shortcuts")}
    for name, (section, keys) in campaign.PARAMETERS.items():
        targets = [f"{section}.{key}" for key in keys]
        if rows.get(name) != targets:
            problems.append(f"campaign: shortcut {name}: documented {rows.get(name)}; write "
                            f"| `{name}` | {', '.join(f'`{t}`' for t in targets)} |")
    problems.extend(f"campaign: shortcut {name}: not in symslide.campaign.PARAMETERS: remove the row"
                    for name in sorted(set(rows) - set(campaign.PARAMETERS)))
    return problems


# --- the log format ---------------------------------------------------------------------------


def _table(text: str, heading: str) -> list[dict[str, str]]:
    return [row for h, rows in markdown_tables(text) if h.lower() == heading.lower() for row in rows]


def _column_problems(text: str, heading: str, expected: tuple[str, ...]) -> list[str]:
    documented = tuple(name for row in _table(text, heading) for name in _code_spans(row.get("column", "")))
    if documented == expected:
        return []
    missing = [c for c in expected if c not in documented]
    extra = [c for c in documented if c not in expected]
    return [f"{heading}: the columns are {list(documented)}; the code's, in order: "
            f"{', '.join(f'`{c}`' for c in expected)} (missing {missing}, unknown {extra})"]


def _constant_problems(text: str) -> list[str]:
    expected = {"FORMAT": [logformat.FORMAT], "QUATERNION_TOLERANCE": [repr(logformat.QUATERNION_TOLERANCE)],
                "WHEEL_COLUMN_PREFIXES": list(logformat.WHEEL_COLUMN_PREFIXES),
                "RUN_STATUSES": list(logformat.RUN_STATUSES)}
    documented = {_plain(row.get("constant", "")): _code_spans(row.get("value", ""))
                  for row in _table(text, "Constants")}
    problems = []
    for name, values in expected.items():
        if documented.get(name) != values:
            problems.append(f"Constants: {name}: documented {documented.get(name)}; write "
                            f"{', '.join(f'`{v}`' for v in values)} (symslide.io.log.{name})")
    problems.extend(f"Constants: {name}: not a constant of symslide.io.log: remove the row"
                    for name in sorted(set(documented) - set(expected)))
    return problems


def _valid_meta() -> dict[str, Any]:
    """The embedded log's metadata plus the optional blocks it lacks (surface, run)."""
    meta = json.loads(embedded.path().with_suffix(".meta.json").read_text(encoding="utf-8"))
    meta.setdefault("surface", {"point": [0.0, 0.0, 2.0], "normal": [0.0, 0.0, -1.0]})
    meta.setdefault("run", {"status": logformat.RUN_STATUSES[0], "t": 1.0, "reason": "none"})
    meta["geometry"].setdefault("rolling_angles_deg", [a + 90.0 for a in meta["geometry"]["wheel_angles_deg"]])
    return meta


def _reader_error(meta: dict[str, Any]) -> str | None:
    """The log reader's message for ``meta`` (None: accepted)."""
    try:
        logformat.Log(meta, {name: np.zeros(2) for name in logformat.REQUIRED_COLUMNS}
                      | {"t": np.array([0.0, 1.0]), "quat_w": np.ones(2)})
    except logformat.LogError as exc:
        return str(exc)
    return None


def _edited(meta: dict[str, Any], key: str, value: Any = MISSING) -> dict[str, Any]:
    """A deep copy of ``meta`` with ``key`` (dotted) set to ``value``, or removed."""
    copy = json.loads(json.dumps(meta))
    *parents, last = key.split(".")
    table = copy
    for parent in parents:
        table = table[parent]
    if value is MISSING:
        table.pop(last, None)
    else:
        table[last] = value
    return copy


def _meta_key_problems(key: str, row: dict[str, str], meta: dict[str, Any]) -> list[str]:
    required = _plain(row.get("required", "")).lower().startswith("yes")
    name = key.split(".")[-1]
    missing = _reader_error(_edited(meta, key))
    problems = []
    if required and (missing is None or name not in missing):
        problems.append(f"Metadata keys: {key}: marked required, but the reader accepts a log without it: write `no`")
    if not required and missing is not None:
        problems.append(f"Metadata keys: {key}: marked optional, but the reader refuses a log without it "
                        f"({missing}): write `yes`")
    wrong = 1 if _plain(row.get("type", "")) == "string" else "not-a-value"
    refused = _reader_error(_edited(meta, key, wrong))
    if refused is None or name not in refused:
        problems.append(f"Metadata keys: {key}: the reader does not check it ({wrong!r} accepted): remove the row")
    return problems


def _known_geometry_keys() -> list[str]:
    try:
        preset("3-wheel").from_meta({"not-a-key": 0})
    except GeometryError as exc:
        return ast.literal_eval(str(exc).split("known: ", 1)[1])
    raise AssertionError("EndEffector.from_meta accepted an unknown key")


def _flat_keys(meta: dict[str, Any], prefix: str = "") -> set[str]:
    keys = set()
    for key, value in meta.items():
        keys.add(prefix + key)
        if isinstance(value, dict) and prefix + key != "controller.params":  # params are free
            keys |= _flat_keys(value, prefix + key + ".")
    return keys


def _meta_problems(text: str) -> list[str]:
    rows = {_plain(row.get("key", "")): row for row in _table(text, "Metadata keys")}
    meta = _valid_meta()
    if _reader_error(meta) is not None:
        raise AssertionError(f"the test's own metadata is refused: {_reader_error(meta)}")
    problems = []
    for key, row in rows.items():
        problems.extend(_meta_key_problems(key, row, meta))
    needed = _flat_keys(meta) | {f"geometry.{k}" for k in _known_geometry_keys()}
    problems.extend(f"Metadata keys: {key}: read by the reader but not documented; add a row"
                    for key in sorted(needed - set(rows)))
    return problems


def log_doc_problems(text: str) -> list[str]:
    """What a log-format doc gets wrong against :mod:`symslide.io.log`, one line per problem."""
    return (_constant_problems(text)
            + _column_problems(text, "Required columns", logformat.REQUIRED_COLUMNS)
            + _column_problems(text, "Optional columns", logformat.OPTIONAL_COLUMN_PATTERNS)
            + _meta_problems(text))


# --- the tests --------------------------------------------------------------------------------


def test_log_format_doc_matches_the_code():
    problems = log_doc_problems(LOG_DOC.read_text(encoding="utf-8"))
    assert not problems, "docs/log-format.md disagrees with symslide/io/log.py:\n" + "\n".join(problems)


def test_scenario_format_doc_matches_the_code():
    problems = scenario_doc_problems(SCENARIO_DOC.read_text(encoding="utf-8"))
    assert not problems, "docs/scenario-format.md disagrees with the code:\n" + "\n".join(problems)


def test_every_scenario_default_is_found():
    unread = [key for key, (_, default) in code_cells().items() if default in ("(unread)",)
              or default.startswith("(computed:")]
    assert not unread, f"keys whose default the renderer cannot find in the code: {unread}"


def test_the_scenario_example_loads():
    blocks = re.findall(r"^```toml\n(.*?)^```", SCENARIO_DOC.read_text(encoding="utf-8"), re.S | re.M)
    assert len(blocks) == 1, "docs/scenario-format.md: expected one ```toml block, the complete example"
    import tomllib

    raw = tomllib.loads(blocks[0])
    assert set(raw) == set(scenario_module.SECTIONS), "the complete example should have every section"
    sc = scenario_module.scenario_from_dict(raw, source=str(SCENARIO_DOC))
    assert sc.geometry.n_wheels == 3 and sc.uncertainty["source"] == "identified"


def test_campaign_doc_matches_the_code():
    problems = campaign_doc_problems(CAMPAIGN_DOC.read_text(encoding="utf-8"))
    assert not problems, "docs/campaign-format.md disagrees with symslide/campaign.py:\n" + "\n".join(problems)


def test_rosbag_mapping_doc_matches_the_code():
    problems = key_set_problems("rosbag-mapping", MAPPING_DOC.read_text(encoding="utf-8"), rosbag.SECTIONS)
    assert not problems, "docs/rosbag-mapping.md disagrees with symslide/io/rosbag.py:\n" + "\n".join(problems)


def test_key_set_checks_catch_a_missing_and_an_extra_row():
    text = MAPPING_DOC.read_text(encoding="utf-8")
    problems = key_set_problems("m", _without_row(text, "max_gap"), rosbag.SECTIONS)
    assert problems == ["m [time] max_gap: not documented; add the row | `max_gap` | DEFAULT | MEANING |"]
    extra = text.replace("| `stamps` |", "| `stomps` | | x |\n| `stamps` |")
    assert key_set_problems("m", extra, rosbag.SECTIONS) == ["m [bag] stomps: not a key of the code's: remove the row"]
    text = CAMPAIGN_DOC.read_text(encoding="utf-8")
    assert any("[campaign] seeds: not documented" in p for p in campaign_doc_problems(_without_row(text, "seeds")))
    assert any("shortcut mu" in p for p in campaign_doc_problems(text.replace("`contact.mu_lateral`", "")))


def _without_row(text: str, key: str) -> str:
    return "\n".join(line for line in text.splitlines() if not line.startswith(f"| `{key}` |"))


@pytest.mark.parametrize("section,key", [("contact", "stiffness"), ("uncertainty", "settle")])
def test_scenario_check_catches_a_missing_an_extra_and_a_wrong_row(section, key):
    text = SCENARIO_DOC.read_text(encoding="utf-8")
    assert any(f"[{section}] {key}: not documented" in p for p in scenario_doc_problems(_without_row(text, key)))
    row = next(line for line in text.splitlines() if line.startswith(f"| `{key}` |"))
    extra = text.replace(row, row + "\n" + row.replace(f"`{key}`", "`no_such_key`"))
    assert any(f"[{section}] no_such_key: not a key" in p for p in scenario_doc_problems(extra))
    wrong = text.replace(row, _with_default(row, "`0.123`"))
    assert any(f"[{section}] {key}: default is" in p for p in scenario_doc_problems(wrong))


def _with_default(row: str, default: str) -> str:
    cells = row.split(" | ")
    cells[2] = default
    return " | ".join(cells)


def test_log_check_catches_a_missing_column_and_a_wrong_constant():
    text = LOG_DOC.read_text(encoding="utf-8")
    dropped = text.replace("`ref_fz`", "`ref_fq`")
    assert any("Optional columns" in p and "ref_fz" in p for p in log_doc_problems(dropped))
    wrong = text.replace(f"`{logformat.QUATERNION_TOLERANCE!r}`", "`0.01`")
    assert any("QUATERNION_TOLERANCE" in p for p in log_doc_problems(wrong))
    lines = text.splitlines()
    unknown = "\n".join(lines + ["", "### Metadata keys", "", "| key | required | type | meaning |",
                                 "| --- | --- | --- | --- |", "| `colour` | no | string | x |"])
    assert any("colour" in p for p in log_doc_problems(unknown))
    assert any("sample_rate_hz: read by the reader but not documented" in p
               for p in log_doc_problems(_without_row(text, "sample_rate_hz")))


if __name__ == "__main__":  # the cells the code implies, for whoever edits docs/scenario-format.md
    for (section, key), (type_word, default) in code_cells().items():
        sys.stdout.write(f"[{section}] | `{key}` | {type_word or '?'} | `{default}` |\n")
