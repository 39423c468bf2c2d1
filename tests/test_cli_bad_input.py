"""The CLI under bad input (issue 18): no traceback, no zero exit after a failure, no user file
changed, every JSON output strict.

One table of (command line, exit code, what stderr must name); each case runs ``cli.main`` in
this process in a fresh folder holding a log, a user's file and folders, and checks:

- the exit code (2 bad input, 1 run failed, 130 interrupted);
- stderr is one ``error:`` line (plus warnings), names the input, and holds no traceback;
- no file that was there before changed (the user's files, the log);
- every ``*.json`` in the folder parses with a strict parser (no NaN / Infinity).

Nothing here runs a long simulation: cases fail before the work, or the work is replaced by a
stub that raises what a failed run raises.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import stat
from pathlib import Path

import numpy as np
import pytest

from symslide import cli
from symslide.cli import main

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "symslide" / "data"
PAPER_D = REPO / "symslide" / "sim" / "scenarios" / "paper-d.toml"
PAPER_3 = REPO / "symslide" / "sim" / "scenarios" / "paper-3wheel.toml"


def _strict(text: str):
    def reject(name):
        raise ValueError(f"non-strict JSON constant {name}")

    return json.loads(text, parse_constant=reject)


def _snapshot(folder: Path) -> dict[str, str]:
    out = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            out[p.relative_to(folder).as_posix()] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


@pytest.fixture()
def work(tmp_path, monkeypatch):
    """A folder with: log.csv (the embedded virtual experiment), huge.csv (a 1e300 cell), a user
    file, a folder, a codegen folder and a report folder holding the user's own files, scenarios
    with a string mass, a NaN CoM and 100 wheels."""
    monkeypatch.chdir(tmp_path)
    shutil.copy(DATA / "push-and-slide-1.csv", tmp_path / "log.csv")
    shutil.copy(DATA / "push-and-slide-1.meta.json", tmp_path / "log.meta.json")
    lines = (tmp_path / "log.csv").read_text().splitlines()
    header = lines[0].split(",")
    row = lines[5].split(",")
    row[header.index("cmd_fz")] = "1e300"
    lines[5] = ",".join(row)
    (tmp_path / "huge.csv").write_text("\n".join(lines) + "\n")
    shutil.copy(DATA / "push-and-slide-1.meta.json", tmp_path / "huge.meta.json")
    (tmp_path / "afile").write_text("the user's file\n")
    (tmp_path / "adir").mkdir()
    (tmp_path / "cg").mkdir()
    (tmp_path / "cg" / "Makefile").write_text("# the user's Makefile\n")
    (tmp_path / "cg" / "README.md").write_text("the user's notes\n")
    (tmp_path / "rep").mkdir()
    (tmp_path / "rep" / "index.html").write_text("<p>the user's page</p>\n")
    (tmp_path / "rep" / "augmented.toml").write_text("# the user's config\n")
    d = PAPER_D.read_text()
    (tmp_path / "heavy.toml").write_text(d.replace("[reference]", '[vehicle]\nmass = "heavy"\n\n[reference]'))
    (tmp_path / "nancom.toml").write_text(d.replace("[reference]", "[vehicle]\ncom_offset = [nan, 0.0, 0.0]\n\n"
                                                                   "[reference]"))
    (tmp_path / "infmass.toml").write_text(d.replace("[reference]", "[vehicle]\nmass = inf\n\n[reference]"))
    angles = ", ".join(f"{3.6 * i:.1f}" for i in range(100))
    (tmp_path / "w100.toml").write_text(PAPER_3.read_text().replace(
        'preset = "3-wheel"', f'preset = "3-wheel"\nwheel_angles_deg = [{angles}]'))
    (tmp_path / "spec.toml").write_text("[campaign]\nname = 'x'\n")
    (tmp_path / "bin.toml").write_bytes(b"\xff\xfe[scenario]\n")
    return tmp_path


# (command line, exit code, substrings stderr must hold). {sys} is skipped where it is missing.
CASES = [
    # output paths: checked before the work, named with the option
    ("stability log.csv --json adir", 2, ["--json adir", "is a folder"]),
    ("stability log.csv --json afile/x.json", 2, ["--json afile/x.json", "afile is a file"]),
    ("stability log.csv --json /sys/x.json", 2, ["--json /sys/x.json", "cannot create files in /sys"]),
    ("stability log.csv --json log.csv", 2, ["--json log.csv", "refusing to overwrite"]),
    ("stability log.csv --figure alpha.txt", 2, ["--figure alpha.txt", "extension"]),
    ("stability log.csv --json a.png --figure a.png", 2, ["--figure a.png", "refusing to overwrite"]),
    ("codegen --out afile", 2, ["--out afile", "is a file"]),
    ("codegen --out cg", 2, ["--out cg", "did not write", "Makefile", "--force"]),
    ("codegen --out new --wheels 9", 2, ["--wheels", "n_wheels"]),
    ("codegen --check nowhere", 2, ["--check nowhere", "no such folder"]),
    ("study force-angle --quick --out afile", 2, ["--out afile", "is a file"]),
    ("study no-such-study --out s", 2, ["unknown study"]),
    ("study force-angle --quick --out s --log missing.csv", 2, ["--log missing.csv", "no such file"]),
    ("reproduce --quick --out afile", 2, ["--out afile", "is a file"]),
    ("discrepancy log.csv --report afile", 2, ["--report afile", "is a file"]),
    ("discrepancy log.csv --report rep", 2, ["--report rep", "index.html", "--force"]),
    ("discrepancy log.csv --config-out model.txt", 2, ["--config-out model.txt", "extension"]),
    ("discrepancy huge.csv --quick", 2, ["huge.csv", "row 5", "cmd_fz", "1e+300"]),
    ("simulate paper-d --out nodir/x.txt", 2, ["--out nodir/x.txt", "extension"]),
    ("simulate paper-d --out afile/x.csv", 2, ["--out afile/x.csv", "afile is a file"]),
    ("simulate paper-d --json adir", 2, ["--json adir", "is a folder"]),
    ("tune --quick --report afile", 2, ["--report afile", "is a file"]),
    ("campaign spec.toml --out afile", 2, ["--out afile", "is a file"]),
    ("campaign missing.toml", 2, ["missing.toml", "no such campaign spec"]),
    ("import missing.bag --map m.toml --out x.csv", 2, ["missing.bag"]),
    # numeric options: finite, in range, the option named
    ("stability log.csv --delta-f nan", 2, ["--delta-f", "finite"]),
    ("stability log.csv --delta-f -5", 2, ["--delta-f", ">= 0"]),
    ("stability log.csv --delta-f abc", 2, ["--delta-f", "number"]),
    ("stability log.csv --r-d-scale 0", 2, ["--r-d-scale", "> 0"]),
    ("stability log.csv --h-scale inf", 2, ["--h-scale", "finite"]),
    ("simulate paper-d --duration -1", 2, ["--duration", "> 0"]),
    ("simulate paper-d --duration nan", 2, ["--duration", "finite"]),
    ("campaign spec.toml --workers 0", 2, ["--workers", ">= 1"]),
    ("codegen --verify --cases -5", 2, ["--cases", ">= 1"]),
    ("codegen --verify --jobs 0", 2, ["--jobs", ">= 1"]),
    ("codegen --verify --duration 0", 2, ["--duration", "> 0"]),
    ("tune --scenarios 3", 2, ["--scenarios", ">= 10"]),
    ("tune --monte-carlo -1", 2, ["--monte-carlo", ">= 0"]),
    ("tune --workers 0", 2, ["--workers", ">= 1"]),
    ("tune --seed 1.5", 2, ["--seed", "whole number"]),
    # bad files and values
    ("stability missing.csv", 2, ["missing.csv", "no such file"]),
    ("stability huge.csv --json s.json", 2, ["huge.csv", "row 5", "column cmd_fz"]),
    ("simulate heavy.toml --quiet", 2, ["heavy.toml", "vehicle.mass", "expected a number", "'heavy'"]),
    ("simulate nancom.toml --quiet", 2, ["nancom.toml", "vehicle.com_offset[0]", "nan"]),
    ("simulate infmass.toml --quiet", 2, ["infmass.toml", "vehicle.mass", "finite"]),
    ("simulate w100.toml --quiet --duration 0.01", 2, ["100"]),  # which layer refuses depends on the backend
    ("simulate no-such-preset", 2, ["no-such-preset", "presets"]),
    ("simulate bin.toml", 2, ["bin.toml", "not UTF-8"]),
    ("simulate adir", 2, ["adir", "is a folder"]),
    ("discrepancy log.csv --model bin.toml --quick", 2, ["bin.toml", "not UTF-8"]),
    ("simulate paper-d --duration 1e-9 --quiet", 2, ["--duration 1e-09", "shorter than one control period"]),
    ("study force-angle --quick --out s --log huge.csv", 2, ["huge.csv", "row 5", "cmd_fz"]),
    ("reproduce --quick --out r --log huge.csv", 2, ["huge.csv", "row 5", "cmd_fz"]),
]


def _argv(line: str) -> list[str]:
    return line.split()


@pytest.mark.parametrize("line, code, needles", CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_one_line_and_changes_nothing(work, capsys, line, code, needles):
    if "/sys/" in line and not Path("/sys").is_dir():
        pytest.skip("no /sys here")
    before = _snapshot(work)
    got = main(_argv(line))
    err = capsys.readouterr().err
    assert got == code, err
    assert "Traceback" not in err
    errors = [ln for ln in err.splitlines() if ": error: " in ln]
    assert len(errors) == 1, err
    assert not [ln for ln in err.splitlines() if ": warning: " not in ln and ": error: " not in ln], err  # no usage
    for needle in needles:
        assert needle in errors[0], (needle, err)
    after = _snapshot(work)
    for rel, digest in before.items():
        assert after.get(rel) == digest, f"{rel} changed or vanished"
    for rel in after:
        if rel.endswith(".json"):
            _strict((work / rel).read_text())


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_a_read_only_folder_is_refused_before_the_work(work, capsys):
    ro = work / "ro"
    ro.mkdir()
    ro.chmod(stat.S_IRUSR | stat.S_IXUSR)
    try:
        assert main(["stability", "log.csv", "--json", "ro/x.json"]) == 2
        assert "--json ro/x.json" in capsys.readouterr().err
    finally:
        ro.chmod(stat.S_IRWXU)


# --- failures of the run, stubbed: the exit code and one line, whatever raised -------------------
def _stub(monkeypatch, exc: BaseException):
    def boom(args):
        raise exc

    parser = cli.build_parser

    def build():
        p = parser()
        for action in p._subparsers._group_actions[0].choices.values():  # every subcommand
            action.set_defaults(func=boom)
        return p

    monkeypatch.setattr(cli, "build_parser", build)


def _simulation_error():
    from symslide.sim.plant import SimulationError

    return SimulationError("step 12 (t = 0.012 s): contact LCP failed")


def _compiler_missing():
    from symslide.model.compiled import CompilerNotFoundError

    return CompilerNotFoundError("no C compiler: 'cc' is not on PATH")


@pytest.mark.parametrize("make_exc, code, needle", [
    (lambda: KeyboardInterrupt(), 130, "interrupted"),
    (_simulation_error, 1, "the simulation failed: step 12"),
    (_compiler_missing, 1, "no C compiler"),
    (lambda: PermissionError(13, "Permission denied", "/x/out.json"), 2, "/x/out.json: Permission denied"),
    (lambda: OSError(28, "No space left on device", "/x/big.csv"), 1, "/x/big.csv: No space left on device"),
    (lambda: np.linalg.LinAlgError("SVD did not converge"), 1, "SVD did not converge"),
    (lambda: TypeError("unsupported operand"), 1, "internal error (TypeError: unsupported operand)"),
], ids=["ctrl-c", "simulation", "compiler", "oserror", "disk-full", "linalg", "bug"])
def test_failures_become_exit_codes_without_traceback(work, monkeypatch, capsys, make_exc, code, needle):
    _stub(monkeypatch, make_exc())
    assert main(["stability", "log.csv"]) == code
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1, err


def test_debug_shows_the_traceback(work, monkeypatch, capsys):
    _stub(monkeypatch, TypeError("unsupported operand"))
    assert main(["stability", "log.csv", "--debug"]) == 1
    assert "Traceback" in capsys.readouterr().err
    monkeypatch.setenv("SYMSLIDE_DEBUG", "1")
    assert main(["stability", "log.csv"]) == 1
    assert "Traceback" in capsys.readouterr().err


# --- clobbering: a folder holding others' files is refused, symslide's own recognized ---------------
def test_codegen_recognizes_its_own_folder_and_refuses_an_edited_one(work, capsys):
    out = work / "gen"
    assert main(["codegen", "--out", str(out), "--wheels", "3"]) == 0
    manifest = _strict((out / ".symslide-manifest.json").read_text())
    assert "Makefile" in manifest["files"] and "symslide_controller.c" in manifest["files"]
    (out / "symslide_controller.o").write_bytes(b"\0")  # what `make` adds is left alone
    assert main(["codegen", "--out", str(out), "--wheels", "3"]) == 0
    (out / "README.md").write_text("my notes\n")
    (out / "notes.txt").write_text("mine\n")
    capsys.readouterr()
    assert main(["codegen", "--out", str(out), "--wheels", "3"]) == 2
    err = capsys.readouterr().err
    assert "README.md" in err and "notes.txt" in err
    assert (out / "README.md").read_text() == "my notes\n"
    assert main(["codegen", "--out", str(out), "--wheels", "3", "--force"]) == 0
    assert (out / "README.md").read_text() != "my notes\n"
    assert (out / "notes.txt").read_text() == "mine\n"  # --force overwrites only what it writes


# --- a diverged run is a failure everywhere -------------------------------------------------------
def test_a_diverged_simulation_fails_and_marks_its_log(work, capsys):
    """push_force = 1e6 in a paper-d copy: the Python loop's state blows up at ~2.1 s (a 2.3 s run, ~3 s).

    (The compiled loop's generated C controller sanitizes its inputs, so it does not diverge here.)"""
    (work / "big.toml").write_text(PAPER_D.read_text().replace("push_force = 7.5", "push_force = 1e6"))
    code = main(["simulate", "big.toml", "--backend", "python", "--duration", "2.3", "--quiet", "--out", "big.csv",
                 "--json", "big.json"])
    captured = capsys.readouterr()
    assert code == 1
    assert "no tip-over" not in captured.out and "DIVERGED" in captured.out
    assert "reference.push_force = 1e+06 N is far outside" in captured.err  # the plausibility warning
    assert "the simulation diverged" in captured.err and "Traceback" not in captured.err
    summary = _strict((work / "big.json").read_text())
    assert summary["status"] == "diverged" and summary["unstable"] is True
    assert 1.5 < summary["diverged_t"] < 2.3 and summary["reason"]
    meta = _strict((work / "big.meta.json").read_text())
    assert meta["run"]["status"] == "diverged" and meta["run"]["t"] == summary["diverged_t"]
    assert main(["stability", "big.csv", "--json", "s.json"]) == 0
    captured = capsys.readouterr()
    assert "diverged at t = " in captured.err and "warning" in captured.err
    assert _strict((work / "s.json").read_text())["run_status"] == "diverged"


def test_a_completed_simulation_says_so(work, capsys):
    assert main(["simulate", "paper-d", "--duration", "0.05", "--quiet", "--out", "ok.csv", "--json", "ok.json"]) == 0
    assert _strict((work / "ok.json").read_text())["status"] == "completed"
    assert _strict((work / "ok.meta.json").read_text())["run"] == {"status": "completed"}


# --- writes: strict JSON, atomic, the umask's mode -------------------------------------------------
def test_stability_json_is_strict_and_logs_follow_the_umask(work, capsys):
    old = os.umask(0o027)
    try:
        assert main(["stability", "log.csv", "--json", "out/s.json"]) == 0
        assert main(["simulate", "paper-d", "--duration", "0.02", "--quiet", "--out", "out/run.csv"]) == 0
    finally:
        os.umask(old)
    _strict((work / "out" / "s.json").read_text())
    for name in ("s.json", "run.csv", "run.meta.json"):
        assert stat.S_IMODE((work / "out" / name).stat().st_mode) == 0o640, name
    assert not [p for p in (work / "out").iterdir() if p.name.startswith(".")]  # no temporary left


def test_implausible_log_warns_and_still_runs(work, capsys):
    meta = json.loads((work / "log.meta.json").read_text())
    meta["geometry"]["wheel_distance"], meta["mass"] = 84.0, 4040.0
    shutil.copy(work / "log.csv", work / "odd.csv")
    (work / "odd.meta.json").write_text(json.dumps(meta))
    assert main(["stability", "odd.csv"]) == 0
    err = capsys.readouterr().err
    assert "geometry.wheel_distance = 84 m is far outside" in err and "mass = 4040 kg is far outside" in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 2


def test_the_normal_force_controller_names_the_wheel_counts_it_serves():
    from symslide.control.laws import NormalForceController
    from symslide.errors import InputError
    from symslide.geometry import EndEffector

    geometry = EndEffector(wheel_distance=0.084, tip_height=0.3, wheel_angles_deg=tuple(3.6 * i for i in range(100)))
    with pytest.raises(InputError, match=r"3, 4, 5, 6 wheels; this geometry has 100 wheels"):
        NormalForceController(geometry)


def test_a_killed_command_still_leaves_its_files_recognized(tmp_path):
    """The journal: files written inside an OutputFolder are recorded as they land, so a command
    killed before its end (a resumable campaign) does not make its own folder foreign."""
    from symslide.errors import OutputError
    from symslide.output import JOURNAL, OutputFolder, atomic_write_text, check_output_dir

    out = tmp_path / "o"
    folder = OutputFolder(out, "--out").__enter__()
    try:
        atomic_write_text(out / "runs" / "a.json", "{}\n")
        assert (out / JOURNAL).is_file()
        check_output_dir(out, "--out")  # killed here: no manifest yet, the journal is enough
        (out / "runs" / "a.json").write_text('{"edited": true}\n')
        with pytest.raises(OutputError, match="a.json"):
            check_output_dir(out, "--out")
    finally:
        folder.__exit__(None, None, None)
    assert not (out / JOURNAL).exists() and (out / ".symslide-manifest.json").is_file()
    check_output_dir(out, "--out")  # the edit happened during the run: the manifest takes it as written


def test_a_campaign_with_runs_that_raised_exits_1(work, monkeypatch, capsys):
    from types import SimpleNamespace

    import symslide.campaign as campaign

    summary = {"name": "x", "n_runs": 4, "computed": 4, "reused": 0, "stale": 0, "failed": 1,
               "overall": {"tipover_rate": 0.25},
               "failures": [{"run_id": "r1", "error": "ScenarioError: scenario.model: expected 'spatial'\n  trace"}]}
    monkeypatch.setattr(campaign, "run_campaign", lambda *a, **k: SimpleNamespace(
        summary=summary, table_path=work / "o" / "results.parquet", summary_path=work / "o" / "summary.json"))
    assert main(["campaign", "spec.toml", "--out", "o", "--json", "c.json"]) == 1
    err = capsys.readouterr().err
    assert "1 of 4 runs raised" in err and "scenario.model" in err and "Traceback" not in err
    assert _strict((work / "c.json").read_text())["failed"] == 1  # the summary is written first


def test_json_to_a_stream_is_written_in_place(work, capsys):
    """--json /dev/null, /dev/stdout: written in place, no temporary file in /dev, no rename over
    the device or the link (a rename would replace /dev/null with a regular file)."""
    before = {p.name for p in Path("/dev").iterdir()}
    assert main(["stability", "log.csv", "--json", "/dev/null"]) == 0
    assert Path("/dev/null").is_char_device()
    assert main(["stability", "log.csv", "--json", "/dev/stdout"]) == 0
    assert Path("/dev/stdout").is_symlink()
    assert not [n for n in {p.name for p in Path("/dev").iterdir()} - before if n.endswith(".tmp")]


def test_a_study_result_nulls_and_flags_undefined_numbers(tmp_path):
    from symslide.studies import Study

    study = Study("x", "X", lambda out, log_path=None, quick=False: {"a": 1.0, "b": [math.nan, 2.0],
                                                                     "c": {"d": math.inf}})
    result = study.run(tmp_path)
    assert result["b"][0] is None and result["c"]["d"] is None
    assert result["non_finite"] == ["/b/0", "/c/d"]
