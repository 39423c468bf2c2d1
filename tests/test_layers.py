"""Layers that flow one way (issue 15, item 5): no module of symslide imports a higher layer.

Every module under ``symslide/`` is parsed with :mod:`ast`; every import it makes (module level
and inside functions, absolute and relative, and ``importlib.import_module`` of a literal name)
is mapped to a layer by the longest matching prefix of :data:`LAYERS`, and an import of a
higher layer fails the test, naming the file, the line and the import. Within the blocks layer
``sim`` and ``control`` do not import ``codegen``, and ``control`` does not import ``sim``
(:data:`FORBIDDEN`). A private name (``_x``) imported from another package fails too.

The table, lowest first:

0. vocabulary: ``symslide.vocabulary`` (vehicle, rotations, planar conventions),
   ``symslide.geometry``, ``symslide.errors``, and the helpers those and every layer use:
   ``symslide.output`` (atomic, checked outputs), ``symslide.plausibility`` (platform
   warnings).
1. model: ``symslide.symbolic``, ``symslide.model``, ``symslide.stability``, and
   ``symslide.io``: the log reader's ``Log.rotation`` evaluates the derived kinematics
   (``symslide.model``), so io sits here, not in the vocabulary; ``symslide.data`` (the
   embedded data sets, returned as logs of ``symslide.io``).
2. blocks: ``symslide.sim``, ``symslide.control``, ``symslide.codegen``.
3. loop: ``symslide.loop`` (the assembled closed loop, both backends; it resolves the
   identified uncertainty and the generated C controller), ``symslide.uncertainty``.
4. studies and front: ``symslide.studies``, ``symslide.synthesis``, ``symslide.discrepancy``,
   ``symslide.campaign``, ``symslide.report``, ``symslide.cli``, ``symslide`` (its
   ``__init__``) and ``symslide.api`` (the front door's functions), and
   ``symslide.codegen.verify`` / ``symslide.codegen.cost``: they verify and time the
   generated controller in closed loops, so they consume the loop layer and sit above it
   (the ``symslide.codegen`` package does not re-export them).

A new module must be placed in the table: an unmapped one fails the test.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "symslide"

VOCABULARY, MODEL, BLOCKS, LOOP, FRONT = range(5)
LAYER_NAMES = ("vocabulary", "model", "blocks", "loop", "studies/front")

#: Module prefix -> layer (the longest matching prefix decides).
LAYERS = {
    "symslide.vocabulary": VOCABULARY, "symslide.geometry": VOCABULARY, "symslide.errors": VOCABULARY,
    "symslide.output": VOCABULARY, "symslide.plausibility": VOCABULARY, "symslide.progress": VOCABULARY,
    "symslide.bootstrap": VOCABULARY,
    "symslide.data": MODEL,
    "symslide.symbolic": MODEL, "symslide.model": MODEL, "symslide.stability": MODEL, "symslide.io": MODEL,
    "symslide.friction": MODEL,
    "symslide.sim": BLOCKS, "symslide.control": BLOCKS, "symslide.codegen": BLOCKS,
    "symslide.loop": LOOP, "symslide.uncertainty": LOOP,
    "symslide.studies": FRONT, "symslide.synthesis": FRONT, "symslide.discrepancy": FRONT,
    "symslide.campaign": FRONT, "symslide.report": FRONT, "symslide.cli": FRONT, "symslide": FRONT,
    "symslide.api": FRONT,
    "symslide.codegen.verify": FRONT, "symslide.codegen.cost": FRONT,
}

#: Entries that name one module, not a prefix: ``symslide`` is the package's ``__init__`` only.
EXACT = {"symslide"}

#: (importer prefix, imported prefix) pairs forbidden even though the layers allow them.
FORBIDDEN = (("symslide.sim", "symslide.codegen"), ("symslide.control", "symslide.codegen"),
             ("symslide.control", "symslide.sim"))


@dataclass(frozen=True)
class Import:
    path: str  # the importing file, relative to the repository
    line: int
    importer: str  # module name
    target: str  # imported module (or the package a name is taken from)
    names: tuple = ()  # names taken from it (``from target import names``)
    use: bool = False  # not an import: an attribute ``alias.name`` of an imported module


def _matches(module: str, prefix: str) -> bool:
    return module == prefix or module.startswith(prefix + ".")


def layer_of(module: str, table: dict = LAYERS) -> int | None:
    best = max((p for p in table if (module == p if p in EXACT else _matches(module, p))), key=len, default=None)
    return None if best is None else table[best]


def _top_package(module: str) -> str:
    """The package a module belongs to for the private-name rule: ``symslide.<first part>``."""
    return ".".join(module.split(".")[:2])


def module_name(path: Path, root: Path = ROOT) -> tuple[str, bool]:
    """(dotted module name, whether it is a package's ``__init__``) of a file under ``root``."""
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    is_package = parts[-1] == "__init__"
    if is_package:
        parts = parts[:-1]
    return ".".join(parts), is_package


def _resolve(module: str, is_package: bool, level: int, name: str | None) -> str:
    base = module.split(".") if is_package else module.split(".")[:-1]
    if level > 1:
        base = base[:len(base) - (level - 1)]
    return ".".join(base + ([name] if name else []))


def _literal_prefix(node: ast.expr) -> str | None:
    """The module name of an ``import_module`` argument: a string, or an f-string's literal head
    up to its last dot (the package it imports from)."""
    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        return node.value
    if isinstance(node, ast.JoinedStr) and node.values and isinstance(node.values[0], ast.Constant):
        head = str(node.values[0].value)
        return head.rsplit(".", 1)[0] if "." in head.lstrip(".") else head.rstrip(".") or "."
    return None


def imports_of(source: str, module: str, is_package: bool, path: str, known: set[str]) -> list[Import]:
    """Every symslide import of one module's source: module level and in functions; and the
    private attributes read of an imported module (``from ..model import compiled`` then
    ``compiled._load``) as uses."""
    out = []
    aliases: dict[str, str] = {}  # local name -> the symslide module it is bound to
    tree = ast.parse(source, filename=path)
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                out.append(Import(path, node.lineno, module, alias.name))
                if alias.asname:
                    aliases[alias.asname] = alias.name
        elif isinstance(node, ast.ImportFrom):
            target = _resolve(module, is_package, node.level, node.module) if node.level else (node.module or "")
            for alias in node.names:
                sub = f"{target}.{alias.name}"
                # ``from pkg import sub``: the submodule when it is one, else a name of pkg.
                if sub in known:
                    out.append(Import(path, node.lineno, module, sub))
                    aliases[alias.asname or alias.name] = sub
                else:
                    out.append(Import(path, node.lineno, module, target, (alias.name,)))
        elif (isinstance(node, ast.Call) and node.args
              and ((isinstance(node.func, ast.Attribute) and node.func.attr == "import_module")
                   or (isinstance(node.func, ast.Name) and node.func.id == "import_module"))):
            name = _literal_prefix(node.args[0])
            if name is None:
                continue
            if name.startswith("."):
                level = len(name) - len(name.lstrip("."))
                name = _resolve(module, is_package, level, name.lstrip(".") or None)
            out.append(Import(path, node.lineno, module, name))
    for node in ast.walk(tree):
        if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases
                and node.attr.startswith("_") and not node.attr.startswith("__")):
            out.append(Import(path, node.lineno, module, aliases[node.value.id], (node.attr,), use=True))
    return [i for i in out if _matches(i.target, "symslide")]


def violations(imports: list[Import], table: dict = LAYERS, forbidden=FORBIDDEN) -> list[str]:
    """One message per upward, forbidden or private cross-package import, or unmapped module."""
    bad = []
    for i in imports:
        src, dst = layer_of(i.importer, table), layer_of(i.target, table)
        where = f"{i.path}:{i.line}: {i.importer}"
        what = i.target + (f" ({', '.join(i.names)})" if i.names else "")
        if src is None or dst is None:
            missing = i.importer if src is None else i.target
            bad.append(f"{where} imports {what}: {missing} has no layer; place it in tests/test_layers.py LAYERS")
            continue
        if dst > src and not i.use:
            bad.append(f"{where} [{LAYER_NAMES[src]}] imports {what} [{LAYER_NAMES[dst]}]: an upward import")
        for low, high in forbidden:
            if not i.use and _matches(i.importer, low) and _matches(i.target, high):
                bad.append(f"{where} imports {what}: {low} must not import {high}")
        private = [n for n in i.names if n.startswith("_") and not n.startswith("__")]
        if private and _top_package(i.importer) != _top_package(i.target):
            verb = "reads" if i.use else "imports"
            bad.append(f"{where} {verb} the private {', '.join(private)} of {i.target} (another package): "
                       "make it public or move the code")
    return bad


def all_imports(root: Path = ROOT) -> list[Import]:
    files = sorted(root.rglob("*.py"))
    known = {module_name(p, root)[0] for p in files}
    out = []
    for p in files:
        module, is_package = module_name(p, root)
        out += imports_of(p.read_text(), module, is_package, str(p.relative_to(root.parent)), known)
    return out


def test_no_module_imports_a_higher_layer():
    imports = all_imports()
    assert len(imports) > 100, "the parser found too few imports: is the walk broken?"
    bad = violations(imports)
    assert not bad, "imports against the layers:\n" + "\n".join(bad)


def test_every_module_has_a_layer():
    unmapped = [m for m in (module_name(p)[0] for p in ROOT.rglob("*.py")) if layer_of(m) is None]
    assert not unmapped, f"modules without a layer in tests/test_layers.py LAYERS: {unmapped}"


# --- the test can fail: synthetic modules -----------------------------------------------------------
KNOWN = {"symslide.sim", "symslide.sim.plant", "symslide.sim.lowlevel", "symslide.control",
         "symslide.control.laws", "symslide.codegen", "symslide.codegen.bindings", "symslide.loop",
         "symslide.loop.python", "symslide.model", "symslide.model.compiled", "symslide.vocabulary",
         "symslide.uncertainty", "symslide.report", "symslide.report.html"}


def _check(source: str, module: str, is_package: bool = False) -> list[str]:
    path = module.replace(".", "/") + ("/__init__.py" if is_package else ".py")
    return violations(imports_of(source, module, is_package, path, KNOWN))


def test_self_test_an_upward_import_in_a_function_fails_naming_file_line_and_import():
    src = "import numpy\n\n\ndef f():\n    from ..loop.python import simulate\n    return simulate\n"
    bad = _check(src, "symslide.sim.plant")
    assert len(bad) == 1
    assert bad[0].startswith("symslide/sim/plant.py:5: symslide.sim.plant [blocks] imports "
                             "symslide.loop.python (simulate) [loop]: an upward import"), bad


@pytest.mark.parametrize("module, source, expected", [
    ("symslide.vocabulary", "from symslide.sim import plant\n", "symslide/vocabulary.py:1:"),
    ("symslide.sim.plant", "import symslide.uncertainty\n", "[loop]: an upward import"),
    ("symslide.sim.plant", "from .. import uncertainty\n", "[loop]: an upward import"),
    ("symslide.control.laws", "from ..sim.plant import Vehicle\n", "symslide.control must not import symslide.sim"),
    ("symslide.control.laws", "def f():\n    from ..codegen.bindings import X\n", "must not import symslide.codegen"),
    ("symslide.sim", "from ..codegen import bindings\n", "symslide.sim must not import symslide.codegen"),
    ("symslide.model.compiled", "import importlib\nimportlib.import_module('symslide.loop.python')\n",
     "[loop]: an upward import"),
    ("symslide.sim.lowlevel", "import importlib\nimportlib.import_module('..uncertainty', __package__)\n",
     "[loop]: an upward import"),
    ("symslide.loop.python", "from ..report.html import CSS\n", "[studies/front]: an upward import"),
    ("symslide.report.html", "from ..model.compiled import _load\n", "imports the private _load"),
    ("symslide.sim.plant", "from ..model import compiled as _c\n\ndef f():\n    return _c._load\n",
     "symslide/sim/plant.py:4: symslide.sim.plant reads the private _load of symslide.model.compiled"),
    ("symslide.sim.plant", "from ..newpackage import x\n", "has no layer"),
])
def test_self_test_synthetic_violations_are_caught(module, source, expected):
    is_package = module == "symslide.sim"
    bad = _check(source, module, is_package)
    assert any(expected in b for b in bad), bad


@pytest.mark.parametrize("module, source", [
    ("symslide.loop.python", "from ..sim.plant import Vehicle\nfrom ..uncertainty import identify\n"),
    ("symslide.control.laws", "from ..vocabulary import Vehicle\nfrom .. import model\n"),
    ("symslide.sim.plant", "from ..control.gains import Gains\nfrom .lowlevel import _private_in_package\n"),
    ("symslide.codegen.bindings", "from ..sim.plant import Vehicle\nfrom ..control import Controller\n"),
    ("symslide.report.html", "import numpy\nfrom ..loop import simulate\n"),
])
def test_self_test_downward_and_sideways_imports_pass(module, source):
    assert _check(source, module) == []
