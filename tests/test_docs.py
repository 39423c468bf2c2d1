"""The tutorial's commands run as written (slow), and what it names exists (fast)."""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
TUTORIAL = REPO / "docs" / "tutorial.md"
FENCE = re.compile(r"^```(\w+)\n(.*?)^```", re.S | re.M)


def blocks(kind: str) -> list[str]:
    return [body for lang, body in FENCE.findall(TUTORIAL.read_text()) if lang == kind]


def commands(kind: str) -> list[list[str]]:
    text = "\n".join(blocks(kind)).replace("\\\n", " ")
    out = []
    for line in text.splitlines():
        line = line.split(" #", 1)[0].strip()
        if line.startswith("symslide "):
            out.append(shlex.split(line.replace('"$OUT', '"OUT').replace("$OUT", "OUT")))
    return out


def test_tutorial_commands_exist_and_examples_parse():
    from symslide.campaign import load_spec
    from symslide.cli import build_parser
    from symslide.io.rosbag import load_mapping
    from symslide.sim.scenario import load_scenario

    parser = build_parser()
    seen = set()
    for argv in commands("bash") + commands("console"):
        sub = argv[1]
        if sub.startswith("-"):
            continue
        seen.add(sub)
        try:
            parser.parse_args(argv[1:])
        except SystemExit as exc:  # argparse exits on an unknown command or option
            raise AssertionError(f"tutorial: `{' '.join(argv)}` does not parse") from exc
    assert {"simulate", "stability", "study", "import", "campaign", "tune", "codegen", "discrepancy"} <= seen
    for path in re.findall(r"docs/(?:examples|campaigns)/[\w.-]+\.toml", TUTORIAL.read_text()):
        assert (REPO / path).is_file(), path
    load_scenario(REPO / "docs/examples/my-tip.toml")
    load_mapping(REPO / "docs/examples/omav-mapping.toml")
    assert len(load_spec(REPO / "docs/examples/tiny-campaign.toml").runs) == 8
    assert len(load_spec(REPO / "docs/campaigns/kn-stiffness.toml").runs) == 200


@pytest.mark.slow
def test_tutorial_runs_as_written(tmp_path):
    script = "\n".join(blocks("bash"))
    assert "OUT=tutorial-out" in script
    script = script.replace("OUT=tutorial-out", f"OUT={shlex.quote(str(tmp_path / 'out'))}")
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}",
           "MPLBACKEND": "Agg"}
    done = subprocess.run(["bash", "-euo", "pipefail", "-c", script], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=1800)
    assert done.returncode == 0, f"stdout:\n{done.stdout[-3000:]}\nstderr:\n{done.stderr[-3000:]}"
    out = tmp_path / "out"
    for name in ("my-tip.parquet", "stability.json", "alpha.png", "flight.csv", "campaign/results.parquet",
                 "campaign/summary.json", "tune.json", "tune/index.html", "codegen.json"):
        assert (out / name).exists(), name
