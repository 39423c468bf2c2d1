"""The ``symslide`` command: derive, stability, study, reproduce.

Exit codes (see :mod:`symslide.errors`): 0 success, 1 the run failed (a diverged simulation, a
solver, compiler or verification failure), 2 bad input (a file, value or option; the message
names it), 130 interrupted. An expected failure is one line on stderr; ``--debug`` (or
``SYMSLIDE_DEBUG=1``) adds the traceback. Every output path is checked before the work starts,
and an output folder holding files symslide did not write is refused unless ``--force``.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import runpy
import sys
import time
import traceback
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, NoReturn, Sequence

import numpy as np

from .codegen import BUILD_PRODUCTS as CODEGEN_BUILD_PRODUCTS  # make's files: left alone by the clobber check
from .errors import (
    EXIT_BAD_INPUT,
    EXIT_INTERRUPTED,
    EXIT_RUN_FAILED,
    InputError,
    RunError,
    SymslideError,
    SymslideWarning,
)
from .output import OutputFolder, check_output_file, save_figure, write_json

__all__ = ["main", "CliError", "guarded"]

DERIVATIONS = ("force_angle", "planar", "spatial", "control", "closed_loop")

#: Log table extensions (``--out LOG``).
LOG_SUFFIXES = (".csv", ".parquet")
#: Figure extensions matplotlib writes (``--figure``).
FIGURE_SUFFIXES = (".png", ".pdf", ".svg", ".jpg", ".jpeg", ".eps", ".ps", ".tif", ".tiff", ".webp")
#: Largest |value| accepted in a log's columns by the commands that compute with it (SI units).
LOG_MAGNITUDE_LIMIT = 1e9


class CliError(InputError):
    """A user-facing error: printed to stderr, exit status 2."""


class _Parser(argparse.ArgumentParser):
    """argparse, with a bad option or value as one stderr line (not the usage block), exit 2."""

    def error(self, message: str) -> NoReturn:
        """Exit 2 with ``message`` on one stderr line."""
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message} (see `{self.prog} --help`)\n")


# --- option values -------------------------------------------------------------------------
def _number(kind: type, *, lo: float | None = None, hi: float | None = None, lo_open: bool = False):
    """Return an argparse ``type``: a finite ``kind`` in [lo, hi] (or (lo, hi] with lo_open)."""

    def parse(text: str):
        try:
            value = kind(text)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"expected {'a whole number' if kind is int else 'a number'}, "
                                             f"got {text!r}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
        if lo is not None and (value <= lo if lo_open else value < lo):
            raise argparse.ArgumentTypeError(f"must be {'>' if lo_open else '>='} {lo:g}, got {text!r}")
        if hi is not None and value > hi:
            raise argparse.ArgumentTypeError(f"must be <= {hi:g}, got {text!r}")
        return value

    parse.__name__ = kind.__name__  # argparse names the type in its messages
    return parse


POSITIVE = _number(float, lo=0.0, lo_open=True)
NONNEGATIVE = _number(float, lo=0.0)
COUNT = _number(int, lo=1)
NONNEGATIVE_INT = _number(int, lo=0)


def _brief(text: Any, limit: int = 200) -> str:
    """Return the first line of ``text``, at most ``limit`` characters (stderr gets one line per failure)."""
    lines = str(text).strip().splitlines() or [""]
    line = lines[0].rstrip()
    if len(line) > limit:
        line = line[:limit].rstrip() + " ..."
    elif len(lines) > 1:
        line += " ..."
    return line


def _log_input_checks(log, where: str) -> None:
    """Warn on a diverged run's log; refuse magnitudes no SI log of this platform holds."""
    run = log.meta.get("run")
    if isinstance(run, dict) and run.get("status") == "diverged":
        t = run.get("t")
        warnings.warn(f"{where}: this log is from a simulation that diverged"
                      + (f" at t = {t:.6g} s" if isinstance(t, (int, float)) else "")
                      + f" ({_brief(run.get('reason', 'no reason given'), 120)}); the numbers describe the part "
                        "before, not an outcome", SymslideWarning, stacklevel=2)
    for name, col in log.data.items():
        arr = np.asarray(col)
        if arr.dtype.kind not in "fiu" or arr.size == 0:
            continue
        mag = np.abs(arr.astype(float))
        k = int(np.argmax(mag))
        if mag[k] > LOG_MAGNITUDE_LIMIT:
            raise InputError(f"{where}: row {k + 1} (t = {float(log.t[k]):.6g} s), column {name}: "
                             f"|value| = {mag[k]:.3g} exceeds {LOG_MAGNITUDE_LIMIT:g}; not a plausible value "
                             "in SI units (m, N, rad, s)")


# --- derive ------------------------------------------------------------------------------
def cmd_derive(args: argparse.Namespace) -> int:
    from .symbolic.export import REPO

    if args.json:
        check_output_file(args.json, "--json")
    folder = REPO / "derivations"
    if not folder.is_dir():
        raise CliError(
            f"derive: {folder} not found; deriving needs a source checkout of symslide "
            "(the installed package already carries the derived model)"
        )
    names = args.only or list(DERIVATIONS)
    unknown = sorted(set(names) - set(DERIVATIONS))
    if unknown:
        raise CliError(f"derive: unknown derivation(s) {unknown}; known: {list(DERIVATIONS)}")
    report = {}
    for name in names:
        t0 = time.perf_counter()
        module = runpy.run_path(str(folder / f"{name}.py"))
        written = module["derivation"]().write()
        report[name] = {"seconds": time.perf_counter() - t0, "artifacts": [str(p) for p in written]}
        print(f"{name}: {len(written)} artifacts in {report[name]['seconds']:.1f} s")
    write_json(args.json, report)
    return 0


# --- stability ---------------------------------------------------------------------------
def cmd_stability(args: argparse.Namespace) -> int:
    from . import stability
    from .io import read_log

    if args.json:
        check_output_file(args.json, "--json", inputs=[args.log])
    if args.figure:
        check_output_file(args.figure, "--figure", suffixes=FIGURE_SUFFIXES, inputs=[args.log, args.json])
    log = read_log(args.log)
    _log_input_checks(log, str(args.log))
    geometry = log.geometry
    if args.r_d_scale != 1.0 or args.h_scale != 1.0:
        geometry = geometry.scaled(wheel_distance=args.r_d_scale, tip_height=args.h_scale)
    f_r, m_r = stability.resultant_wrench(log, inertial=args.inertial)
    fa = stability.force_angle(geometry.contact_points, f_r, m_r)
    below = fa.alpha < 0
    dt = np.diff(log.t, append=log.t[-1])
    run_meta = log.meta.get("run")
    run: dict[str, Any] = run_meta if isinstance(run_meta, dict) else {}
    payload: dict[str, Any] = {
        "log": str(args.log),
        "run_status": run.get("status", "unknown"),
        "geometry": geometry.to_meta(),
        "wrench": "commanded, d'Alembert (inertial)" if args.inertial else "commanded (paper eq. fr_mr)",
        "n_samples": int(log.n_samples),
        "alpha_min": float(fa.alpha.min()),
        "alpha_min_t": float(log.t[int(np.argmin(fa.alpha))]),
        "alpha_median": float(np.median(fa.alpha)),
        "fraction_below_zero": float(below.mean()),
        "seconds_below_zero": float(dt[below].sum()),
        "predicted_tipover_intervals": stability.flag_intervals(log.t, below),
    }
    if run.get("status") == "diverged":
        payload["diverged_t"], payload["diverged_reason"] = run.get("t"), run.get("reason")
    if log.has(*[f"fn_{i + 1}" for i in range(log.n_wheels)]):
        fn = log.normal_forces()
        mask = stability.contact_mask(fn, args.delta_f)
        payload["normal_force_criterion"] = {
            "delta_F": args.delta_f,
            "fraction_full_contact": float(mask.all(axis=1).mean()),
            "fraction_some_wheel_out": float((mask.any(axis=1) & ~mask.all(axis=1)).mean()),
        }
    else:
        payload["normal_force_criterion"] = "skipped: the log has no fn_* columns"
    if args.figure:
        _alpha_figure(log.t, fa.alpha, below, args.figure)
        payload["figure"] = str(args.figure)
    write_json(args.json, payload)
    print(
        f"{args.log}: alpha min {payload['alpha_min']:.4g} at t = {payload['alpha_min_t']:.2f} s; "
        f"below zero {100 * payload['fraction_below_zero']:.1f} % of samples in "
        f"{len(payload['predicted_tipover_intervals'])} interval(s)"
        + ("; the run DIVERGED (see the warning)" if run.get("status") == "diverged" else "")
    )
    return 0


def _alpha_figure(t, alpha, below, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 3))
    ax.plot(t, alpha, lw=0.8)
    ax.axhline(0, color="k", lw=0.5)
    ax.fill_between(t, 0, 1, where=below, color="gold", alpha=0.4, transform=ax.get_xaxis_transform(),
                    label="alpha < 0")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("alpha")
    ax.legend(loc="upper right")
    fig.tight_layout()
    save_figure(fig, path, dpi=120)
    plt.close(fig)


def _check_log_out(path: str, option: str, inputs: Sequence[str | None] = ()) -> Path:
    """Check a log output: .csv or .parquet, and its NAME.meta.json sidecar, both writable."""
    out = check_output_file(path, option, suffixes=LOG_SUFFIXES, inputs=inputs)
    check_output_file(out.with_suffix(".meta.json"), f"{option} (its metadata file)", inputs=inputs)
    return out


# --- simulate ----------------------------------------------------------------------------
def cmd_simulate(args: argparse.Namespace) -> int:
    from .io import write_log
    from .loop import simulate
    from .sim.scenario import load_scenario

    backend = args.backend or ("python" if args.plant else "compiled")
    if backend == "compiled" and args.plant:
        raise InputError(f"--plant {args.plant}: the compiled backend steps its own plant (the generated C of "
                         "the symslide plant); use --backend python to choose the plant")
    scenario_file = args.scenario if Path(args.scenario).is_file() else None
    if args.out:
        _check_log_out(args.out, "--out", inputs=[scenario_file])
    if args.json:
        check_output_file(args.json, "--json", inputs=[scenario_file, args.out])
    scenario = load_scenario(args.scenario)
    period = 1.0 / scenario.controller_rate_hz
    if args.duration is not None and args.duration < period:
        raise CliError(f"--duration {args.duration:g}: shorter than one control period of {scenario.name} "
                       f"({period:g} s): the log would have no rows")
    result = simulate(scenario, backend=backend, controller=args.controller, plant=args.plant or "symslide",
                      progress=not args.quiet, duration=args.duration)
    if args.out:
        write_log(result.log, Path(args.out))
    write_json(args.json, result.summary)
    s = result.summary
    if result.error:
        print(f"{scenario.name} with {s['controller']} ({s['plant']}): DIVERGED at t = {s.get('diverged_t', 0):.4g} s "
              f"(no outcome)" + (f"; log {args.out} (marked diverged)" if args.out else ""))
        raise RunError(f"the simulation diverged: {_brief(result.error)}"
                       + (f" (the full reason in {args.json})" if args.json else ""))
    outcome = "tip-over" if s["tipover"] else "no tip-over"
    if s["unstable"]:
        outcome += ", unstable"
    print(f"{scenario.name} with {s['controller']} ({s['plant']}): {outcome}; max |e_n| "
          f"{s['max_abs_en'] if s['max_abs_en'] is None else round(s['max_abs_en'], 3)} N; "
          f"complementarity residual {s['complementarity_residual_max']:.2g}"
          + (f"; log {args.out}" if args.out else ""))
    return 0


# --- codegen -----------------------------------------------------------------------------
def cmd_codegen(args: argparse.Namespace) -> int:
    from .codegen import generator
    from .codegen.generator import CodegenError

    if not (args.out or args.verify or args.check):
        raise CliError("codegen: give --out DIR (generate), --verify (prove it) and/or --check DIR (staleness)")
    if args.json:
        check_output_file(args.json, "--json")
    if args.check and not Path(args.check).is_dir():
        raise CliError(f"--check {args.check}: no such folder")
    if args.out:
        try:
            for n in args.wheels:  # a bad count is bad input, found before the folder is looked at
                generator.function_for(n)
        except CodegenError as exc:
            raise CliError(f"--wheels: {exc}") from None
    folder = OutputFolder(args.out, "--out", force=args.force, ignore=CODEGEN_BUILD_PRODUCTS) if args.out else None
    payload: dict[str, Any] = {}
    with folder or contextlib.nullcontext():
        try:
            if args.check:
                problems = generator.stale(args.check)
                payload["check"] = {"folder": args.check, "stale": problems}
                for line in problems:
                    print(f"stale: {line}", file=sys.stderr)
                if problems:
                    write_json(args.json, payload)
                    raise RunError(f"{args.check} is stale; regenerate with `symslide codegen --out {args.check}`")
                print(f"codegen: {args.check} is up to date")
            if args.out:
                written = generator.write(args.out, args.wheels)
                payload["generated"] = {"out": args.out, "files": [str(p) for p in written]}
                print(f"codegen: {len(written)} files in {args.out}; build with `make -C {args.out}`")
        except CodegenError as exc:
            raise CliError(f"codegen: {exc}") from None
    if args.verify:
        from .codegen.verify import verify

        duration = None if args.full else args.duration
        result = verify(scenarios=args.scenarios, plants=args.plants, duration=duration, cases_per_set=args.cases,
                        seed=args.seed, directory=args.out, jobs=args.jobs,
                        progress=None if args.quiet else (lambda msg: print(msg, flush=True)))
        if "generated" in payload:
            result["details"]["generated"] = payload["generated"]
        payload = result
        d = result["differential"]
        print(f"codegen --verify: {'passed' if result['passed'] else 'FAILED'}; differential {d['cases']} cases, "
              f"max abs error {d['max_abs_error']:.3g}, {d['mode_mismatches']} mode/flag mismatches; "
              f"{sum(r['same_outcome'] and r['max_abs_state_diff'] <= 1e-9 for r in result['closed_loop'])}/"
              f"{len(result['closed_loop'])} closed loops match")
        write_json(args.json, payload)
        if not result["passed"]:
            raise RunError("the verification failed: the C controller and the Python controller disagree "
                           f"(details in {args.json})" if args.json else "the verification failed")
        return 0
    write_json(args.json, payload)
    return 0


# --- studies -----------------------------------------------------------------------------
def _check_log_in(path: str | None, option: str = "--log") -> None:
    """Read and check a study's log before the studies start (its errors name file, row, column)."""
    if not path:
        return
    if not Path(path).exists() and not Path(path).with_suffix(".csv").exists() \
            and not Path(path).with_suffix(".parquet").exists():
        raise CliError(f"{option} {path}: no such file")
    from .io import read_log

    _log_input_checks(read_log(path), str(path))


def _study_folder(args: argparse.Namespace) -> OutputFolder:
    """Return the output folder of ``study`` and ``reproduce`` (created).

    The log and ``--json`` are checked first, before any work.
    """
    _check_log_in(args.log)
    if args.json:
        check_output_file(args.json, "--json", inputs=[args.log])
    folder = OutputFolder(args.out, "--out", force=args.force)
    folder.path.mkdir(parents=True, exist_ok=True)
    return folder


def cmd_study(args: argparse.Namespace) -> int:
    from .studies import STUDIES

    if args.name not in STUDIES:
        raise CliError(f"study: unknown study {args.name!r}; known: {sorted(STUDIES)}")
    with _study_folder(args) as folder:
        out = folder.path
        result = STUDIES[args.name].run(out, log_path=Path(args.log) if args.log else None, quick=args.quick)
    write_json(args.json, result)
    print(f"{args.name}: figures and numbers in {out}")
    return 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    from .studies import StudyError, run_all

    with _study_folder(args) as folder:
        out = folder.path
        try:
            summary = run_all(out, quick=args.quick, log_path=Path(args.log) if args.log else None)
        except StudyError as exc:
            raise RunError(f"{exc}; the page {out / 'index.html'} shows what ran and the tracebacks") from None
    write_json(args.json, summary)
    print(f"reproduce: {out / 'index.html'} and {out / 'summary.json'}")
    return 0


# --- tune --------------------------------------------------------------------------------------
def cmd_tune(args: argparse.Namespace) -> int:
    from .synthesis import tune

    n, runs = args.scenarios, args.monte_carlo
    if args.quick:
        n, runs = min(n, 200), min(runs, 10)
    if n < 10:
        raise CliError(f"--scenarios must be >= 10, got {n}")
    if args.json:
        check_output_file(args.json, "--json")
    log = None
    if args.log:
        from .io import read_log

        if not Path(args.log).is_file():
            raise CliError(f"--log: {args.log}: no such file")
        log = read_log(args.log)
    folder = OutputFolder(args.report, "--report", force=args.force) if args.report else None
    with folder or contextlib.nullcontext():
        out = tune(args.scenario, n_scenarios=n, mc_runs=runs, report_dir=args.report, quick=args.quick,
                   workers=args.workers, scheduler=args.scheduler, progress=not args.quiet, seed=args.seed, log=log)
    write_json(args.json, out)
    mc = out.get("monte_carlo")
    print(f"tune: k_n = {out['k_n']:.4f}, tau_max = {out['tau_max']:.3f} N m, filter {out['pressure_filter']:g} s, "
          f"worst-case margin {out['worst_case_margin']:.3f} N, stability margin x{out['stability_margin']:.2f}, "
          f"{out['scenarios']} models in {out['seconds']:.1f} s"
          + (f"; Monte Carlo violations {mc['violation_rate']:.3f} (k_n = 0.5: {mc['baseline_violation_rate']:.3f}, "
             f"certificate {mc['total_seconds']:.0f} s)" if mc else ""))
    return 0


# --- import (ROS bags) ---------------------------------------------------------------------
def cmd_import(args: argparse.Namespace) -> int:
    try:
        from .io.rosbag import import_bag
    except ImportError as exc:  # pragma: no cover - the extra is missing
        raise CliError(f"import: needs the rosbags package; install symslide[ros] ({exc})") from None
    if not Path(args.bag).exists():
        raise CliError(f"{args.bag}: no such bag file or folder")
    if not Path(args.map).is_file():
        raise CliError(f"--map {args.map}: no such file")
    _check_log_out(args.out, "--out", inputs=[args.bag, args.map])
    if args.json:
        check_output_file(args.json, "--json", inputs=[args.bag, args.map, args.out])
    log = import_bag(Path(args.bag), Path(args.map), out=Path(args.out))
    ros = log.meta["ros"]
    payload = {"bag": str(args.bag), "mapping": str(args.map), "log": str(args.out), "n_samples": log.n_samples,
               "sample_rate_hz": log.meta["sample_rate_hz"], "duration_s": float(log.t[-1]),
               "columns": log.columns, "t0_ns": ros["t0_ns"], "topics": ros["topics"], "twist": ros["twist"]}
    write_json(args.json, payload)
    print(f"{args.bag}: {log.n_samples} samples at {log.meta['sample_rate_hz']:g} Hz "
          f"({payload['duration_s']:.2f} s) from {len(ros['topics'])} topics -> {args.out}")
    return 0


# --- campaign ------------------------------------------------------------------------------
def cmd_campaign(args: argparse.Namespace) -> int:
    from .campaign import run_campaign

    if not Path(args.spec).is_file():
        raise CliError(f"{args.spec}: no such campaign spec")
    out_dir = Path(args.out) if args.out else Path(f"{Path(args.spec).stem}-campaign")
    if args.json:
        check_output_file(args.json, "--json", inputs=[args.spec])
    with OutputFolder(out_dir, "--out", force=args.force):
        result = run_campaign(Path(args.spec), out_dir, scheduler=args.scheduler, workers=args.workers,
                              progress=not args.quiet, fresh=args.fresh, reuse_stale=args.reuse_stale)
    write_json(args.json, result.summary)
    s = result.summary
    print(f"campaign {s['name']}: {s['n_runs']} runs ({s['computed']} computed, {s['reused']} reused, "
          f"{s['stale']} stale redone, {s['failed']} failed); tip-over rate {s['overall']['tipover_rate']:.3f}; "
          f"table {result.table_path}, summary {result.summary_path}")
    if s["failed"]:
        # A run that raised is no outcome (a diverged one is: status "error"); it is redone on resume.
        first = (s.get("failures") or [{}])[0].get("error") or "see the summary"
        raise RunError(f"{s['failed']} of {s['n_runs']} runs raised and are not kept (first: {_brief(first, 160)}; "
                       f"all in {result.summary_path}); run the campaign again to redo them")
    return 0


# --- discrepancy -------------------------------------------------------------------------
def cmd_discrepancy(args: argparse.Namespace) -> int:
    from .discrepancy import Discrepancy, load_config
    from .discrepancy.report import write_report
    from .io import read_log

    if args.json:
        check_output_file(args.json, "--json", inputs=[args.log, args.model])
    config_out = args.config_out or (Path(args.report) / "augmented.toml" if args.report else None)
    if args.config_out:
        check_output_file(args.config_out, "--config-out", suffixes=(".toml",), inputs=[args.log, args.model])
    folder = OutputFolder(args.report, "--report", force=args.force) if args.report else None
    log = read_log(args.log)
    _log_input_checks(log, str(args.log))
    config = load_config(args.model) if args.model else None
    kw: dict[str, Any] = {"max_windows": 40, "max_effects": 2} if args.quick else {}
    with folder or contextlib.nullcontext():
        try:
            d = Discrepancy(config, candidates=args.candidates, **kw).fit(log)
        except np.linalg.LinAlgError as exc:
            raise RunError(f"the fit failed on {args.log}: {exc}") from None
        result = d.to_dict()
        if config_out:
            d.config_.write(Path(config_out))
            result["augmented_config"] = str(config_out)
        if args.report:
            result["report"] = write_report(d, Path(args.report), quick=args.quick)
    write_json(args.json, result)
    named = ", ".join(e["name"] for e in result["effects"]) or "none"
    unexplained = ", ".join(u["channel"] for u in result["unexplained"]) or "none"
    # A nuisance fit its direct estimate contradicts is said here, not only in the JSON.
    suspect = ", ".join(f"{c['effect']}.{c['parameter']} {c['status']}"
                        for c in result["nuisance_checks"] if not c["ok"])
    # Why a dynamics effect is not named (contradicted, not identifiable, ...) is part of the answer.
    unnamed = ", ".join(f"{r['name']} {r['verdict']}" for r in result.get("identifiability", [])
                        if r["verdict"] != "named")
    surface = result.get("surface_estimate") or {}
    print(f"discrepancy: effects {named}; unexplained {unexplained}"
          + (f"; not named: {unnamed}" if unnamed else "")
          + (f"; surface from partial contact ({surface['how']})" if surface.get("full_contact") is False else "")
          + (f"; nuisance checks failed: {suspect}" if suspect else "")
          + (f"; report {Path(args.report) / 'index.html'}" if args.report else ""))
    return 0


# --- parser ------------------------------------------------------------------------------
_Options = Callable[[argparse.ArgumentParser], None]  # adds one command's options to its parser
FORCE_HELP = "write into an output folder that holds files symslide did not write (they may be overwritten)"


@dataclass(frozen=True)
class _Command:
    """One subcommand: what runs it, its help, its options and the options every such command takes."""

    name: str
    func: Callable[[argparse.Namespace], int]
    help: str
    description: str
    options: _Options
    writes_folder: bool  # takes --force (see ``OutputFolder``)
    json: str | None  # help of its --json option: every command that computes numbers writes them


_COMMANDS: list[_Command] = []  # in the order of `symslide --help`


def _command(name: str, func: Callable[[argparse.Namespace], int], *, help: str, description: str,
             writes_folder: bool = False, json: str | None = None) -> Callable[[_Options], _Options]:
    """Declare the command ``name``, run by ``func``, whose options the decorated function adds."""
    def declare(options: _Options) -> _Options:
        _COMMANDS.append(_Command(name, func, help, description, options, writes_folder, json))
        return options

    return declare


@_command("derive", cmd_derive, help="derive the symbolic models and regenerate the library's artifacts",
          description="Run the sympy derivations in derivations/ and write the serialized "
                      "casadi Functions, generated numpy modules and derivations/out/*.md.",
          json="write timings and artifact paths here")
def _derive_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--only", nargs="+", metavar="NAME", help=f"derive only these ({', '.join(DERIVATIONS)})")


@_command("stability", cmd_stability, help="force-angle measure and contact criterion on a log",
          json="write the numbers here", description="Compute the force-angle tip-over stability measure "
          "alpha over a log (CSV or Parquet, symslide log format) from its commanded wrench.")
def _stability_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("log", help="log file (NAME.csv or NAME.parquet with NAME.meta.json)")
    p.add_argument("--figure", metavar="PNG", help="plot alpha over time with the predicted tip-over intervals")
    p.add_argument("--inertial", action="store_true",
                   help="subtract the measured inertia (d'Alembert) from the commanded wrench")
    p.add_argument("--r-d-scale", type=POSITIVE, default=1.0, help="scale the wheel distance r_d (design what-if; > 0)")
    p.add_argument("--h-scale", type=POSITIVE, default=1.0, help="scale the tip height h (design what-if; > 0)")
    p.add_argument("--delta-f", type=NONNEGATIVE, default=1.0,
                   help="contact margin delta_F for the normal-force criterion, N (>= 0)")


@_command("simulate", cmd_simulate, help="simulate a scenario in closed loop and write its log",
          description="Simulate a scenario (a TOML file or a preset) with the complementarity-"
                      "contact plant, the low-level system, the sensors and a controller.",
          json="write the summary (tip-over intervals, max |e_n|, residual)")
def _simulate_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="scenario TOML file or preset name (see symslide.sim.scenario.PRESET_NAMES)")
    p.add_argument("--controller", choices=["normal-force", "impedance", "generated-c"],
                   help="override the scenario's controller (generated-c: the generated C normal-force controller)")
    p.add_argument("--backend", choices=["compiled", "python"],
                   help="the closed loop: compiled (default: every block in C, the generated C controller) or "
                        "python (the Python blocks; the default when --plant is given)")
    p.add_argument("--plant", choices=["symslide", "compiled", "mujoco"],
                   help="python backend: the plant, symslide (Python, default), compiled (its generated C step) "
                        "or the MuJoCo peer")
    p.add_argument("--duration", type=POSITIVE, help="override the scenario's duration, s (> 0)")
    p.add_argument("--out", metavar="LOG", help="write the log here (.csv or .parquet, plus .meta.json)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


@_command("codegen", cmd_codegen, help="generate the C controller, check it is current, prove it against Python",
          description="Generate the C99 normal-force controller from the derived model (DIR/"
                      "symslide_controller.h/.c, generated laws, Makefile, README, C tests); --verify "
                      "runs the differential test and the closed loops against the Python controller.",
          writes_folder=True, json="write the verification (or generation) report here")
def _codegen_options(p: argparse.ArgumentParser) -> None:
    from .codegen.verify import CLOSED_LOOP_DURATION, CLOSED_LOOP_SCENARIOS

    p.add_argument("--out", metavar="DIR", help="write the generated controller here (then `make -C DIR`)")
    p.add_argument("--wheels", type=int, nargs="+", default=[2, 3, 4, 5, 6], metavar="N",
                   help="wheel counts to serve (2 = planar; default 2 3 4 5 6)")
    p.add_argument("--check", metavar="DIR", help="fail (exit 1) when DIR is stale against the derived model")
    p.add_argument("--verify", action="store_true", help="differential test and closed loops (DIR's C if --out)")
    p.add_argument("--scenarios", nargs="+", default=list(CLOSED_LOOP_SCENARIOS), metavar="NAME",
                   help="closed-loop scenarios (default: the paper's)")
    p.add_argument("--plants", nargs="+", default=["symslide", "mujoco"], choices=["symslide", "compiled", "mujoco"],
                   help="closed-loop plants (default: symslide mujoco)")
    p.add_argument("--duration", type=POSITIVE, default=CLOSED_LOOP_DURATION,
                   help=f"simulated seconds per closed-loop run (default {CLOSED_LOOP_DURATION:g})")
    p.add_argument("--full", action="store_true", help="run every scenario to its own end")
    p.add_argument("--cases", type=COUNT, default=8000, help="differential cases per wheel count and parameter set")
    p.add_argument("--seed", type=NONNEGATIVE_INT, default=0, help="seed of the differential cases")
    p.add_argument("--jobs", type=COUNT, default=2, help="parallel processes for the closed loops (>= 1)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")


@_command("study", cmd_study, help="run one study of the paper", description="Run one study; see `reproduce` for all.",
          writes_folder=True, json="write the study's numbers here")
def _study_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("name", help="study name (force-angle, design-guidelines, ...)")
    p.add_argument("--out", default="study-out", help="output folder for figures")
    p.add_argument("--log", help="log to analyse (default: the embedded virtual experiment)")
    p.add_argument("--quick", action="store_true", help="a smaller, faster version")


@_command("reproduce", cmd_reproduce, help="run every study and write DIR/index.html and DIR/summary.json",
          description="Run every study on the embedded defaults and write an HTML page with "
                      "the figures and tables, and summary.json.", writes_folder=True,
          json="also write the summary here")
def _reproduce_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--quick", action="store_true", help="a smaller, faster version")
    p.add_argument("--log", help="log to analyse instead of the embedded virtual experiment")


@_command("discrepancy", cmd_discrepancy, help="find, name and fix the gap between the model and a log",
          description="Multi-step-ahead replay of a log through the model, localization of the "
                      "gap, fit and greedy selection of candidate effects (held-out scored), "
                      "the augmented model configuration and an HTML report.", writes_folder=True,
          json="write effects, gap_before, gap_after, unexplained here")
def _discrepancy_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("log", help="log file (NAME.csv or NAME.parquet with NAME.meta.json)")
    p.add_argument("--model", metavar="CONFIG", help="model configuration: a scenario TOML (optionally with a "
                                                     "[discrepancy] table) or preset; default: the log's metadata")
    p.add_argument("--report", metavar="DIR", help="write the HTML report and figures here")
    p.add_argument("--config-out", metavar="TOML", help="write the augmented configuration here "
                                                        "(default DIR/augmented.toml)")
    p.add_argument("--candidates", nargs="+", metavar="EFFECT", help="consider only these effects")
    p.add_argument("--quick", action="store_true", help="fewer windows, at most two effects")


@_command("import", cmd_import, help="convert a ROS 1 or ROS 2 bag to a log (CSV or Parquet)",
          description="Convert a ROS bag (ROS 1 .bag file or ROS 2 bag directory) to the symslide "
                      "log format: topics, units and frames as the mapping TOML says "
                      "(see symslide.io.rosbag), resampled onto one time base.",
          json="write what was converted (topics, samples, span) here")
def _import_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("bag", help="ROS 1 .bag file or ROS 2 bag directory")
    p.add_argument("--map", required=True, metavar="MAPPING.toml", help="topic -> channel mapping")
    p.add_argument("--out", required=True, metavar="LOG", help="output log (.csv or .parquet, plus .meta.json)")


@_command("campaign", cmd_campaign, help="run a grid or random design of simulations and aggregate tip-over rates",
          description="Run a campaign (TOML spec: scenarios x parameters x seeds, see "
                      "symslide.campaign) on a local process pool or a Dask cluster; resumable: "
                      "finished runs in OUT/runs are kept. Writes OUT/results.parquet and "
                      "OUT/summary.json.", writes_folder=True, json="also write the summary here")
def _campaign_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("spec", help="campaign spec (TOML)")
    p.add_argument("--out", metavar="DIR", help="output folder (default: ./NAME-campaign for SPEC NAME.toml)")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="Dask scheduler address (tcp://host:8786); default: local pool")
    p.add_argument("--workers", type=COUNT, help="local pool size (default: all cores; >= 1); 1 runs in this process")
    p.add_argument("--fresh", action="store_true", help="discard finished runs in OUT and start over")
    p.add_argument("--reuse-stale", action="store_true",
                   help="keep finished runs computed by another version of the simulator/model (default: redo them)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


@_command("tune", cmd_tune, help="robust synthesis of k_n, tau_max and the pressure filter, with a certificate",
          description="Worst-case synthesis over sampled models of the uncertainty sets identified "
                      "from a log (sampled closed loop linearized from the model; ipopt epigraph) for "
                      "the extended law and the paper's, the stress set beside them, the scenario "
                      "statement with discarded models, a Monte Carlo certificate per arm in the "
                      "compiled closed loop (k_n = 0.5, paper tuned, extended tuned), python-control "
                      "analysis, and the HTML report.", writes_folder=True, json="write the numbers here")
def _tune_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="paper-3wheel", help="scenario giving the loop's structure (preset or TOML)")
    p.add_argument("--scenarios", type=_number(int, lo=10), default=1000, metavar="N",
                   help="sampled models (>= 10; default 1000)")
    p.add_argument("--monte-carlo", type=NONNEGATIVE_INT, default=500, metavar="N",
                   help="certificate runs per arm (0: none; default 500)")
    p.add_argument("--log", metavar="PATH", help="identify the sets from this log (default: the virtual experiment)")
    p.add_argument("--report", metavar="DIR", help="write DIR/index.html and its figures")
    p.add_argument("--quick", action="store_true", help="200 models, 10 certificate runs, one pass")
    p.add_argument("--workers", type=COUNT, help="local pool size for the certificate (>= 1)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="Dask scheduler for the certificate")
    p.add_argument("--seed", type=NONNEGATIVE_INT, default=0)
    p.add_argument("--quiet", action="store_true", help="no progress output")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="symslide",
        description="Contact dynamics, tip-over analysis and normal-force control for "
                    "push-and-slide aerial robots with non-actuated wheels.",
    )
    parser.add_argument("--debug", action="store_true", default=False,
                        help="show the traceback of a failure (also SYMSLIDE_DEBUG=1)")
    # --debug also after the command; SUPPRESS keeps a subcommand from resetting the top-level value.
    common = _Parser(add_help=False)
    common.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                        help="show the traceback of a failure (also SYMSLIDE_DEBUG=1)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for command in _COMMANDS:
        p = sub.add_parser(command.name, parents=[common], help=command.help, description=command.description)
        command.options(p)
        if command.json:
            p.add_argument("--json", metavar="PATH", help=command.json)
        if command.writes_folder:
            p.add_argument("--force", action="store_true", help=FORCE_HELP)
        p.set_defaults(func=command.func)
    return parser


def _failure(exc: BaseException) -> tuple[int, str]:
    """Return the exit code and the one-line message of a failure."""
    from .sim.plant import SimulationError

    if isinstance(exc, SimulationError):  # a RunError: exit 1
        return EXIT_RUN_FAILED, f"the simulation failed: {exc}"
    if isinstance(exc, SymslideError):
        return exc.exit_code, str(exc)
    if isinstance(exc, np.linalg.LinAlgError):
        return EXIT_RUN_FAILED, f"a linear-algebra step failed: {exc}"
    if isinstance(exc, OSError):
        reason = exc.strerror or str(exc)
        names = [n for n in (exc.filename, getattr(exc, "filename2", None)) if n]
        # A path that is missing, of the wrong kind or not permitted is bad input; a full disk or an
        # I/O error is the run failing.
        bad_path = isinstance(exc, (FileNotFoundError, PermissionError, IsADirectoryError, NotADirectoryError,
                                    FileExistsError))
        return (EXIT_BAD_INPUT if bad_path else EXIT_RUN_FAILED), (
            f"{' -> '.join(map(str, names))}: {reason}" if names else reason)
    if isinstance(exc, KeyError):
        # Legacy library errors: a KeyError's str() is the repr of its argument.
        return EXIT_BAD_INPUT, str(exc.args[0]) if exc.args else "missing key"
    if isinstance(exc, ValueError):
        return EXIT_BAD_INPUT, str(exc)
    if isinstance(exc, MemoryError):
        return EXIT_RUN_FAILED, "out of memory"
    return EXIT_RUN_FAILED, (f"internal error ({type(exc).__name__}: {exc}); this is a bug in symslide, "
                             "rerun with --debug for the traceback")


@contextlib.contextmanager
def _one_line_warnings(prog: str, debug: bool) -> Iterator[None]:
    """Warnings as one line each on stderr (``PROG: warning: ...``), not Python's two-line form."""
    if debug:
        yield
        return
    seen: set[tuple[type, str]] = set()
    with warnings.catch_warnings():
        def show(message, category, filename, lineno, file=None, line=None):
            # Once per finding: a scenario re-validated after a change (``NAME (modified)``)
            # repeats its plausibility warnings under another file label.
            key = (category, str(message).split(": ", 1)[-1])
            if key in seen:
                return
            seen.add(key)
            kind = "" if issubclass(category, (SymslideWarning, UserWarning)) else f" ({category.__name__})"
            print(f"{prog}: warning: {message}{kind}", file=sys.stderr)

        warnings.showwarning = show
        yield


def guarded(prog: str, call, debug: bool = False) -> int:
    """Run ``call()`` and turn what it raises into one stderr line and an exit code.

    The one place expected failures become exit codes (``main`` runs every command through it):
    0 (or what ``call`` returns), 1 run failed, 2 bad input, 130 interrupted.
    """
    with _one_line_warnings(prog, debug):
        try:
            return int(call() or 0)
        except KeyboardInterrupt:
            if debug:
                traceback.print_exc()
            print(f"{prog}: interrupted", file=sys.stderr)
            return EXIT_INTERRUPTED
        except BrokenPipeError:
            # stdout closed early (`symslide ... | head`): nothing left to tell.
            with contextlib.suppress(OSError):
                sys.stdout = open(os.devnull, "w")
            return EXIT_RUN_FAILED
        except Exception as exc:  # noqa: BLE001 - the one place failures become exit codes
            code, message = _failure(exc)
            if debug:
                traceback.print_exc()
            print(f"{prog}: error: {message if debug else _brief(message, 400)}", file=sys.stderr)
            return code


def debug_requested(args: argparse.Namespace | None = None) -> bool:
    """``--debug`` was given, or ``SYMSLIDE_DEBUG`` is set (not "0")."""
    return bool(getattr(args, "debug", False)) or os.environ.get("SYMSLIDE_DEBUG", "") not in ("", "0")


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; returns its exit code (0, 1 run failed, 2 bad input, 130 interrupted)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse: --help (0, re-raised) or a bad option (2, returned: one exit path)
        if exc.code in (0, None):
            raise
        return exc.code if isinstance(exc.code, int) else EXIT_BAD_INPUT
    return guarded(f"symslide {args.command}", lambda: args.func(args), debug_requested(args))


if __name__ == "__main__":
    sys.exit(main())
