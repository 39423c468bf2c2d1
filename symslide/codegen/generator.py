"""Generate the C controller: casadi's C of the derived controller Functions plus the hand-written shell."""

from __future__ import annotations

import functools
import hashlib
import json
import re
from pathlib import Path
from typing import Any

import casadi as ca

from ..errors import RunError
from ..output import atomic_write_text
from . import layout
from .layout import MAX_WHEELS, MEASUREMENTS, OUTPUTS, PARAMS, SUPPORTED_WHEELS

__all__ = ["FILES", "GEN_PREFIX", "TEMPLATES", "CodegenError", "function_for", "generated_function",
           "render", "write", "stale", "source_hash"]

TEMPLATES = Path(__file__).resolve().parent / "templates"
GEN_PREFIX = "symslide_gen_"
#: Files ``symslide codegen --out DIR`` writes, relative to DIR.
FILES = ("symslide_controller.h", "symslide_controller.c", "symslide_controller_gen.c", "Makefile", "README.md",
         "tests/test_controller.c", "symslide_controller.json")
_CASADI_OPTIONS: dict[str, Any] = {"with_header": False, "casadi_int": "int", "casadi_real": "double",
                                   "with_export": False, "with_mem": False}


class CodegenError(RunError):
    """The derived Functions do not fit the shell (an unknown input, a sparse output, ...)."""


def function_for(n_wheels: int) -> str:
    """Name of the derived casadi Function serving ``n_wheels`` (2 is the planar model)."""
    if n_wheels not in SUPPORTED_WHEELS:
        raise CodegenError(f"n_wheels: the derived controllers serve {SUPPORTED_WHEELS}, got {n_wheels!r}")
    return "normal_force_controller_planar" if n_wheels == 2 else f"normal_force_controller_{n_wheels}"


@functools.lru_cache(maxsize=None)
def generated_function(n_wheels: int) -> ca.Function:
    """Return the derived Function for ``n_wheels``, renamed with :data:`GEN_PREFIX` (same algorithm).

    Raises
    ------
    CodegenError
        When the renamed Function's instruction list differs from the derived one.
    """
    from .. import model

    fn = model.function(function_for(n_wheels))
    sym = fn.sx_in()
    out = ca.Function(GEN_PREFIX + fn.name(), sym, fn.call(sym), fn.name_in(), fn.name_out())
    same = out.n_instructions() == fn.n_instructions() and all(
        fn.instruction_id(k) == out.instruction_id(k)
        and list(fn.instruction_input(k)) == list(out.instruction_input(k))
        and list(fn.instruction_output(k)) == list(out.instruction_output(k))
        and (fn.instruction_id(k) != ca.OP_CONST or fn.instruction_constant(k) == out.instruction_constant(k))
        for k in range(fn.n_instructions()))
    if not same:
        raise CodegenError(f"{fn.name()}: renaming changed its algorithm; the C would not be the derived law")
    for i in range(fn.n_in()):
        if not fn.sparsity_in(i).is_dense():
            raise CodegenError(f"{fn.name()}: input {fn.name_in(i)!r} is sparse; the shell passes dense vectors")
    return out


def _sources(wheels) -> dict[str, str]:
    """Repository-relative path (or a label) -> sha256 of everything the generated C depends on."""
    from ..model import DATA_DIR

    here = Path(__file__).resolve().parent
    files = [DATA_DIR / f"{function_for(n)}.casadi" for n in wheels]
    files += [here / "generator.py", here / "layout.py"] + sorted(TEMPLATES.iterdir())
    root = here.parents[1]
    out = {}
    for p in files:
        try:
            key = p.resolve().relative_to(root).as_posix()
        except ValueError:
            key = p.name
        out[key] = hashlib.sha256(p.read_bytes()).hexdigest()
    out["casadi"] = ca.CasadiMeta.version()  # casadi.__version__, which its stubs lack
    return out


def source_hash(sources: dict[str, str]) -> str:
    """Return the hash of the generated sources (path -> text) as a hex digest."""
    return hashlib.sha256(json.dumps(sources, sort_keys=True).encode()).hexdigest()


# --- C fragments ------------------------------------------------------------------------------
def _c_double(x: float) -> str:
    s = repr(float(x))
    return s if any(c in s for c in ".en") else s + ".0"


_PER_WHEEL = {"k_n": "SYMSLIDE_MAX_WHEELS", "pressure": "SYMSLIDE_MAX_WHEELS", "e_n": "SYMSLIDE_MAX_WHEELS",
              "points": "3 * SYMSLIDE_MAX_WHEELS", "k_n_recovery": "SYMSLIDE_MAX_WHEELS",
              "integral_n": "SYMSLIDE_MAX_WHEELS"}


def _member(f: layout.Field) -> str:
    size = f"[{_PER_WHEEL.get(f.name, f.size)}]" if f.size > 1 else ""
    return f"  {f.ctype} {f.name}{size};  /* {f.unit}: {f.doc} */\n"


def _casadi_source(fns: list[ca.Function]) -> str:
    cg = ca.CodeGenerator("symslide_controller_gen", dict(_CASADI_OPTIONS))
    for fn in fns:
        cg.add(fn)
    text = cg.dump()

    # casadi leaves some parameters unused; -Wextra -Werror needs them consumed.
    def consume(match: re.Match) -> str:
        params = [p.strip() for p in match.group(2).split(",") if p.strip() and p.strip() != "void"]
        names = [re.split(r"[\s\*]+", p)[-1] for p in params]
        uses = "".join(f" (void){n};" for n in names)
        return match.group(0) + ("\n " + uses if uses else "")

    text = re.sub(r"^((?:static )?[A-Za-z_][\w \*]*?\b\w+)\(([^()]*)\)\s*\{$", consume, text, flags=re.M)
    return text


def _arg_expr(name: str, planar: bool) -> str:
    spatial = {
        "fn": "m->pressure", "p": "m->position", "quat": "m->quaternion", "v": "m->velocity", "omega": "m->omega",
        "est_fz": "&m->est_wrench[2]", "ref_p": "m->ref_position", "ref_v": "m->ref_velocity",
        "ref_a": "m->ref_acceleration", "ref_quat": "m->ref_quaternion", "ref_fz": "&m->ref_force",
        "integral": "&s->integral", "k_p": "p->k_p", "k_d": "p->k_d", "k_R": "p->k_R", "k_w": "p->k_w",
        "k_force": "k_force", "tau_max": "p->tau_max", "delta_F": "&p->delta_F", "dt": "&p->dt", "m": "&p->mass",
        "J": "p->inertia", "g": "&p->gravity", "k_n": "p->k_n", "points": "p->points",
    }
    planar_map = {
        "fn": "m->pressure", "pose": "pose", "velocity": "velocity", "est_fz": "&m->est_wrench[2]",
        "ref_pose": "ref_pose", "ref_v": "ref_v", "ref_a": "ref_a", "ref_fz": "&m->ref_force",
        "integral": "&s->integral", "gains": "gains", "k_n": "&p->k_n[0]", "tau_max": "&p->tau_max[1]",
        "delta_F": "&p->delta_F", "dt": "&p->dt", "m": "&p->mass", "J": "&p->inertia[1]", "g": "&p->gravity",
        "points": "p->points",
    }
    extension = {"integral_n": "s->integral_n", "contact_prev": "s->contact_prev", "dk_n_rec": "dk_n_rec",
                 "k_rate": "&p->k_rate", "k_In": "&p->k_In", "mu_hat": "&p->mu_hat", "slide_eps": "&p->slide_speed_eps",
                 "hysteresis": "&p->hysteresis"}
    spatial.update(extension)
    planar_map.update(extension)
    table = planar_map if planar else spatial
    if name not in table:
        raise CodegenError(f"input {name!r} of the derived controller has no measurement or parameter in the shell "
                           f"(known: {sorted(table)})")
    return table[name]


def _law(n: int, fn: ca.Function) -> str:
    planar = n == 2
    tag = "planar" if planar else str(n)
    lines = [f"/* {fn.name()}: {n} wheels{' (planar model)' if planar else ''}; "
             f"{fn.n_instructions()} casadi instructions */",
             f"static int symslide_law_{tag}(const symslide_params_t* p, const symslide_measurements_t* m, "
             "const symslide_controller_t* s, symslide_law_out_t* r) {",
             f"  const double* arg[{max(1, fn.sz_arg())}];",
             f"  double* res[{max(1, fn.sz_res())}];",
             f"  int iw[{max(1, fn.sz_iw())}];",
             f"  double w[{max(1, fn.sz_w())}];"]
    for i in range(fn.n_out()):
        lines.append(f"  double o_{fn.name_out(i)}[{max(1, fn.nnz_out(i))}];")
    if not planar:
        lines.append("  double k_force[2];")
    lines.append("  double dk_n_rec[SYMSLIDE_MAX_WHEELS];  /* the recovery gain as its difference from k_n */")
    lines.append("  int i;")
    lines.append(f"  for (i = 0; i < {1 if planar else n}; ++i) dk_n_rec[i] = p->k_n_recovery[i] - p->k_n[i];")
    if planar:
        lines.append(_fill("planar_locals.c.in", {}).rstrip("\n"))
    else:
        lines.append("  k_force[0] = p->k_f; k_force[1] = p->k_I;")
    if fn.sz_arg() > fn.n_in():
        lines.append(f"  for (i = {fn.n_in()}; i < {fn.sz_arg()}; ++i) arg[i] = 0;")
    if fn.sz_res() > fn.n_out():
        lines.append(f"  for (i = {fn.n_out()}; i < {fn.sz_res()}; ++i) res[i] = 0;")
    for i in range(fn.n_in()):
        lines.append(f"  arg[{i}] = {_arg_expr(fn.name_in(i), planar)};  /* {fn.name_in(i)} [{fn.nnz_in(i)}] */")
    for i in range(fn.n_out()):
        if not fn.sparsity_out(i).is_dense():
            raise CodegenError(f"{fn.name()}: output {fn.name_out(i)!r} is sparse")
        lines.append(f"  res[{i}] = o_{fn.name_out(i)};")
    lines.append(f"  if ({fn.name()}(arg, res, iw, w, 0) != 0) return -1;")
    outs = {fn.name_out(i): fn.nnz_out(i) for i in range(fn.n_out())}
    planes = 1 if planar else n
    expected = {"wrench": 3 if planar else 6, "integral_next": 1, "e_n": planes,
                ("beta" if planar else "mode"): 1}
    if not planar:
        expected["mask"] = 1
    for key, size in expected.items():
        if outs.get(key) != size:
            raise CodegenError(f"{fn.name()}: expected output {key!r} of {size} values, got {outs.get(key)}")
    if planar:
        lines.append("  r->wrench[0] = o_wrench[0]; r->wrench[1] = 0.0; r->wrench[2] = o_wrench[1];")
        lines.append("  r->wrench[3] = 0.0; r->wrench[4] = -o_wrench[2]; r->wrench[5] = 0.0;")
        lines.append("  r->mode_or_beta = o_beta[0];")
        lines.append("  r->mask = 0.0;")
    else:
        lines.append("  for (i = 0; i < 6; ++i) r->wrench[i] = o_wrench[i];")
        lines.append("  r->mode_or_beta = o_mode[0];")
        lines.append("  r->mask = o_mask[0];")
    lines.append("  r->integral_next = o_integral_next[0];")
    lines.append(f"  for (i = 0; i < {planes}; ++i) r->e_n[i] = o_e_n[i];")
    if "integral_n_next" in outs:  # the extended law's states (the spatial model)
        for key, size in (("integral_n_next", planes), ("contact_next", n)):
            if outs[key] != size:
                raise CodegenError(f"{fn.name()}: expected output {key!r} of {size} values, got {outs[key]}")
        lines.append(f"  for (i = 0; i < {planes}; ++i) r->integral_n_next[i] = o_integral_n_next[i];")
        lines.append(f"  for (i = 0; i < {n}; ++i) r->contact_next[i] = o_contact_next[i];")
    lines.append("  return 0;")
    lines.append("}")
    return "\n".join(lines) + "\n"


_RULE_TEXT = {"nonneg": "must be finite and >= 0", "positive": "must be finite and > 0", "finite": "must be finite",
              "planes": "must be finite and >= 0 for each plane in use",
              "inertia": "must be finite with J_xx, J_yy, J_zz > 0",
              "points": "must be finite, consecutive contact points distinct in the (x_B, y_B) plane",
              "wheels": f"must be one of {', '.join(map(str, SUPPORTED_WHEELS))}"}


def _checks() -> tuple[str, str]:
    checks, strings = [], []
    for idx, f in enumerate(PARAMS):
        ptr = f"p->{f.name}" if f.size > 1 else f"&p->{f.name}"
        cond = {
            "nonneg": f"!symslide_all_at_least({ptr}, {f.size}, 0.0, 0)",
            "positive": f"!symslide_all_at_least({ptr}, {f.size}, 0.0, 1)",
            "finite": f"!symslide_all_finite({ptr}, {f.size})",
            "planes": f"!symslide_all_at_least({ptr}, planes, 0.0, 0)",
            "inertia": f"!symslide_all_finite({ptr}, 6) || !symslide_all_at_least({ptr}, 3, 0.0, 1)",
            "points": f"p->n_wheels > 2 && !symslide_points_ok({ptr}, p->n_wheels)",
            "wheels": None,
        }[f.rule]
        if cond is not None:
            checks.append(f"  if ({cond}) return SYMSLIDE_ERR_PARAM - {idx};\n")
        strings.append(f'    case SYMSLIDE_ERR_PARAM - {idx}: return "params.{f.name}: {_RULE_TEXT[f.rule]} '
                       f'({f.unit})";\n')
    return "".join(checks), "".join(strings)


def _defaults(wheels) -> str:
    out = []
    for n in wheels:
        values = layout.default_params(n)
        out.append(f"    case {n}:\n")
        for f in PARAMS:
            v = values[f.name]
            if f.ctype == "int":
                out.append(f"      params->{f.name} = {int(v[0])};\n")
                continue
            for k, x in enumerate(v):
                if x != 0.0:
                    idx = f"[{k}]" if f.size > 1 else ""
                    out.append(f"      params->{f.name}{idx} = {_c_double(x)};\n")
        out.append("      break;\n")
    return "".join(out)


def _measurement_refs(access: str):
    """Yield (field, C pointer, C count) per measurement field, reached through ``access``.

    ``access`` is ``"m."`` or ``"meas->"``; the pressure counts the wheels in use, ``n``.
    """
    for f in MEASUREMENTS:
        ptr = f"{access}{f.name}" if f.size > 1 else f"&{access}{f.name}"
        yield f, ptr, "n" if f.name == "pressure" else str(f.size)


def _sanitize() -> str:
    lines = []
    for f, ptr, count in _measurement_refs("m."):
        quat = 1 if "quaternion" in f.name else 0
        lines.append(f"    symslide_sanitize({ptr}, {count}, p->{f.limit}, {quat}, &fault);")
    return "\n".join(lines)


def _in_range() -> str:
    terms = [f"symslide_in_range({ptr}, {count}, p->{f.limit})" for f, ptr, count in _measurement_refs("meas->")]
    return " &\n        ".join(terms)


def _readme_tables() -> dict[str, str]:
    def table(fields):
        rows = ["| field | size | unit | meaning |", "| --- | --- | --- | --- |"]
        for f in fields:
            size = _PER_WHEEL.get(f.name, str(f.size)).replace("SYMSLIDE_", "").replace("*", "×")
            extra = f" (limit: `{f.limit}`)" if f.limit else ""
            rows.append(f"| `{f.name}` | {size} | {f.unit} | {f.doc}{extra} |")
        return "\n".join(rows)

    faults = "\n".join(f"| `SYMSLIDE_FAULT_{k}` | {v} | {d} |" for k, (v, d) in layout.FAULTS.items())
    return {"PARAM_TABLE": table(PARAMS), "MEAS_TABLE": table(MEASUREMENTS), "OUTPUT_TABLE": table(OUTPUTS),
            "FAULT_TABLE": "| bit | value | meaning |\n| --- | --- | --- |\n" + faults}


def _fill(template: str, values: dict[str, str]) -> str:
    text = (TEMPLATES / template).read_text()
    for key, value in values.items():
        text = text.replace(f"@{key}@", value)
    left = sorted(set(re.findall(r"@([A-Z_]+)@", text)))
    if left:
        raise CodegenError(f"template {template}: unfilled placeholder(s) {left}")
    return text


def render(wheels=SUPPORTED_WHEELS) -> dict[str, str]:
    """Every file of the generated controller, by path relative to the output folder.

    Parameters
    ----------
    wheels : sequence of int
        Wheel counts to serve (2 is the planar model); default all the derived ones.
    """
    wheels = tuple(sorted(set(int(n) for n in wheels)))
    if not wheels:
        raise CodegenError("wheels: at least one wheel count is needed")
    for n in wheels:
        function_for(n)
    fns = [generated_function(n) for n in wheels]
    sources = _sources(wheels)
    digest = source_hash(sources)
    stamp = (f"Generated by `symslide codegen` (symslide.codegen.generator) from the derived casadi Functions "
             f"{', '.join(function_for(n) for n in wheels)}; source hash {digest[:16]}. Do not edit: change "
             "derivations/control.py, run `symslide derive`, then `symslide codegen`.")
    checks, strings = _checks()
    protos = "".join(f"int {fn.name()}(const double** arg, double** res, int* iw, double* w, int mem);\n"
                     for fn in fns)
    dispatch = "".join(f"    case {n}: rc = symslide_law_{'planar' if n == 2 else n}(p, use, ctrl, &r); "
                       "break;\n" for n in wheels)
    header = _fill("symslide_controller.h.in", {
        "STAMP": stamp, "SOURCE_HASH": digest, "MAX_WHEELS": str(MAX_WHEELS),
        "MODES": "".join(f"#define SYMSLIDE_MODE_{k} {v}\n" for k, v in layout.MODES.items()),
        "FAULTS": "".join(f"#define SYMSLIDE_FAULT_{k} {v}u  /* {d} */\n" for k, (v, d) in layout.FAULTS.items()),
        "PARAM_FIELDS": "".join(map(_member, PARAMS)), "MEAS_FIELDS": "".join(map(_member, MEASUREMENTS)),
        "OUTPUT_FIELDS": "".join(map(_member, OUTPUTS)), "SUPPORTED": ", ".join(map(str, wheels)),
    })
    shell = _fill("symslide_controller.c.in", {
        "STAMP": stamp, "GEN_PROTOTYPES": protos,
        "SUPPORTED_CASES": "".join(f"    case {n}:\n" for n in wheels), "DEFAULTS": _defaults(wheels),
        "CHECKS": checks, "ERROR_STRINGS": strings, "LAWS": "\n".join(_law(n, fn) for n, fn in zip(wheels, fns)),
        "SANITIZE": _sanitize(), "IN_RANGE": _in_range(), "DISPATCH": dispatch,
    })
    gen = (f"/* symslide_controller_gen.c: casadi's CodeGenerator output for the derived controller laws.\n"
           f" * {stamp}\n */\n" + _casadi_source(fns))
    files = {
        "symslide_controller.h": header,
        "symslide_controller.c": shell,
        "symslide_controller_gen.c": gen,
        "Makefile": _fill("Makefile.in", {}),
        "README.md": _fill("README.md.in", {"STAMP": stamp, "SUPPORTED": ", ".join(map(str, wheels)),
                                            **_readme_tables()}),
        "tests/test_controller.c": _fill("test_controller.c", {}),
    }
    manifest = {"generator": "symslide.codegen", "wheels": list(wheels), "source_hash": digest, "sources": sources,
                "files": {k: hashlib.sha256(v.encode()).hexdigest() for k, v in sorted(files.items())}}
    files["symslide_controller.json"] = json.dumps(manifest, indent=2) + "\n"
    return files


def write(out: str | Path, wheels=SUPPORTED_WHEELS) -> list[Path]:
    """Write the generated controller into ``out`` (created); returns the written paths."""
    out = Path(out)
    files = render(wheels)
    written = []
    for rel, text in files.items():
        path = out / rel
        atomic_write_text(path, text)  # a reader (make) never sees half a file; the umask's mode
        written.append(path)
    return written


def stale(directory: str | Path) -> list[str]:
    """Return what in a generated folder differs from a fresh generation (empty: up to date).

    Compares the recorded source hashes first (naming the changed source), then every file
    byte for byte against :func:`render` with the folder's wheel counts.
    """
    directory = Path(directory)
    info_path = directory / "symslide_controller.json"
    if not info_path.exists():
        return [f"{info_path} is missing: not a generated controller folder"]
    info = json.loads(info_path.read_text())
    wheels = info.get("wheels", list(SUPPORTED_WHEELS))
    problems = []
    current = _sources(wheels)
    for key in sorted(set(current) | set(info.get("sources", {}))):
        if current.get(key) != info.get("sources", {}).get(key):
            problems.append(f"source {key} changed since {directory} was generated")
    fresh = render(wheels)
    for rel, text in fresh.items():
        path = directory / rel
        if not path.exists():
            problems.append(f"{rel} is missing")
        elif path.read_text() != text:
            problems.append(f"{rel} differs from a fresh generation")
    return problems
