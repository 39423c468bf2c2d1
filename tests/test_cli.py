"""The symslide command: help, numbers as JSON, and errors that name the bad input."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from symslide.cli import main

LOG = Path(__file__).resolve().parents[1] / "symslide" / "data" / "push-and-slide-1.csv"


def test_help_lists_every_command(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for command in ("derive", "stability", "study", "reproduce"):
        assert command in out


@pytest.mark.parametrize("command", ["derive", "stability", "study", "reproduce"])
def test_each_command_has_help(command, capsys):
    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0
    assert "--json" in capsys.readouterr().out


def test_stability_writes_numbers(tmp_path):
    out = tmp_path / "s.json"
    assert main(["stability", str(LOG), "--json", str(out), "--figure", str(tmp_path / "a.png")]) == 0
    data = json.loads(out.read_text())
    assert data["n_samples"] == 4000
    assert data["alpha_min"] < data["alpha_median"]
    assert 0 <= data["fraction_below_zero"] <= 1
    assert (tmp_path / "a.png").stat().st_size > 0
    # Doubling r_d enlarges the support: the median margin grows.
    out2 = tmp_path / "s2.json"
    assert main(["stability", str(LOG), "--json", str(out2), "--r-d-scale", "2"]) == 0
    assert json.loads(out2.read_text())["alpha_median"] > data["alpha_median"]


def test_bad_log_exits_nonzero_naming_the_file_and_column(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    shutil.copy(LOG.with_suffix(".meta.json"), tmp_path / "bad.meta.json")
    lines = LOG.read_text().splitlines()[:5]
    header = lines[0].split(",")
    drop = header.index("quat_w")
    bad.write_text("\n".join(",".join(c for k, c in enumerate(line.split(",")) if k != drop) for line in lines) + "\n")
    assert main(["stability", str(bad), "--json", str(tmp_path / "x.json")]) == 2
    err = capsys.readouterr().err
    assert "bad.csv" in err and "quat_w" in err
    assert not (tmp_path / "x.json").exists()


def test_console_script_runs():
    exe = shutil.which("symslide") or None
    cmd = [exe] if exe else [sys.executable, "-m", "symslide.cli"]
    result = subprocess.run([*cmd, "stability", "/does/not/exist.csv"], capture_output=True, text=True)
    assert result.returncode == 2 and "exist.csv" in result.stderr
