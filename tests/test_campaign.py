"""Campaigns: spec expansion and errors, the per-run function, resuming after an interruption,
and the same aggregate from the local pool and from a Dask LocalCluster."""

from __future__ import annotations

import json
import os
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from symslide.campaign import CampaignError, CampaignRun, aggregate, load_spec, run_campaign, run_one
from symslide.sim.scenario import load_scenario

# Short runs: settled full contact at ~1 s, part of one slide; about a second of compute each.
SHORT = {"approach_time": 1.0, "push_start": 1.0, "slide_start": 1.3, "period": 0.6, "cycles": 1}


def spec(**campaign):
    base = {"name": "tiny", "scenarios": ["paper-a"], "duration": 1.8, "seeds": [0, 1]}
    return {"campaign": {**base, **campaign}, "overrides": {"reference": SHORT},
            "parameters": {"k_n": [0.1, 0.5]}}


AGGREGATES = ("overall", "by_scenario", "by_parameter")


def test_grid_expands_in_design_order():
    s = load_spec({**spec(scenarios=["paper-a", "paper-b"]), "parameters": {"k_n": [0.1, 0.5], "mu": [0.05, 0.1]}})
    assert len(s.runs) == 2 * 2 * 2 * 2
    first = s.runs[0]
    assert (first.scenario, first.params, first.seed) == ("paper-a", {"k_n": 0.1, "mu": 0.05}, 0)
    assert [r.seed for r in s.runs[:4]] == [0, 1, 0, 1]
    assert s.runs[8].scenario == "paper-b"
    sc = s.runs[3].build()  # k_n 0.1, mu 0.1, seed 1
    assert sc.gains.k_n == 0.1 and sc.contact.mu_roll == 0.1 and sc.contact.mu_lateral == 0.1 and sc.seed == 1
    assert sc.reference.approach_time == 1.0
    assert len({r.run_id for r in s.runs}) == len(s.runs)


def test_random_design_is_seeded():
    raw = {"campaign": {"scenarios": ["paper-a"], "design": "random", "samples": 5, "seed": 3},
           "parameters": {"stiffness": {"low": 1e3, "high": 1e5, "log": True}, "push_force": {"values": [10, 15]},
                          "reference.a_max": {"low": 0.5, "high": 2.5}}}
    a, b = load_spec(raw).runs, load_spec(raw).runs
    assert [r.params for r in a] == [r.params for r in b]
    assert all(1e3 <= r.params["stiffness"] <= 1e5 and r.params["push_force"] in (10, 15) for r in a)
    assert a[0].build().contact.stiffness == a[0].params["stiffness"]
    other = load_spec({**raw, "campaign": {**raw["campaign"], "seed": 4}}).runs
    assert [r.params for r in other] != [r.params for r in a]


@pytest.mark.parametrize("change, message", [
    ({"parameters": {"k_q": [1]}}, r"parameters.k_q: unknown parameter"),
    ({"parameters": {"contact.hardness": [1]}},
     r"parameters.contact.hardness: no scenario key 'hardness' in \[contact\]"),
    ({"parameters": {"k_n": {"low": 0.1, "high": 0.5}}}, r"parameters.k_n: a grid needs a list of values"),
    ({"parameters": {"k_n": [0.1, -1.0]}}, r"scenario 'paper-a' with k_n = -1.0: .*controller.k_n: gains must be >= 0"),
    ({"campaign": {"scenarios": ["paper-z"]}}, r"campaign.scenarios\[0\]: paper-z: no such scenario file or preset"),
    ({"campaign": {"scenarios": ["paper-a"], "workers": 3}}, r"campaign.workers: unknown key"),
    ({"campaign": {"scenarios": ["paper-a"], "design": "random"}}, r"campaign.samples: design = 'random' needs"),
    ({"parameters": {"tipover": [1]}}, r"parameters.tipover: clashes with a result column"),
])
def test_spec_errors_name_the_key(change, message):
    raw = spec()
    for k, v in change.items():
        raw[k] = v
    with pytest.raises(CampaignError, match=message):
        load_spec(raw, source="camp.toml")


def test_spec_file_errors(tmp_path):
    with pytest.raises(CampaignError, match=r"nothere.toml: no such campaign spec"):
        load_spec(tmp_path / "nothere.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[campaign\n")
    with pytest.raises(CampaignError, match=r"bad.toml: not valid TOML"):
        load_spec(bad)


def test_run_one_is_picklable_and_reports_margins():
    run = load_spec(spec()).runs[0]
    again = pickle.loads(pickle.dumps(run))
    assert again.run_id == run.run_id
    row = run_one(again)
    assert row["status"] == "ok", row["error"]
    assert row["full_contact_reached"] and row["first_full_contact_t"] < 1.5
    assert row["min_fn_margin"] is not None and row["max_abs_en"] >= 0 and row["alpha_min"] is not None
    assert row["params"] == {"k_n": 0.1} and row["seed"] == 0
    # A run built from a Scenario object (as the robust-synthesis Monte Carlo does) is the same run.
    sc = load_scenario("paper-a").replace(reference=SHORT, scenario={"seed": 0}, controller={"k_n": 0.1})
    same = CampaignRun.from_scenario(sc, params={"k_n": 0.1}, duration=1.8)
    assert run_one(same)["max_abs_en"] == row["max_abs_en"]


def test_run_one_reports_failures_instead_of_raising():
    bad = CampaignRun(scenario_raw={"scenario": {"model": "cubic"}}, scenario="bad")
    row = run_one(bad)
    assert row["status"] == "failed" and "scenario.model" in row["error"]
    assert aggregate([row])["overall"]["n_failed"] == 1


@pytest.fixture(scope="module")
def serial(tmp_path_factory):
    out = tmp_path_factory.mktemp("serial")
    return run_campaign(spec(), out, workers=1, progress=False)


def test_serial_campaign_table_and_summary(serial):
    import pandas as pd

    s = serial.summary
    assert s["n_runs"] == 4 and s["computed"] == 4 and s["reused"] == 0 and s["failed"] == 0
    assert s["overall"]["n_finished"] == 4
    assert set(s["by_parameter"]["k_n"]) == {"0.1", "0.5"}
    assert s["by_parameter"]["k_n"]["0.1"]["n_runs"] == 2
    on_disk = json.loads(serial.summary_path.read_text())
    assert on_disk["overall"] == s["overall"]
    df = pd.read_parquet(serial.table_path)
    assert list(df["index"]) == [0, 1, 2, 3] and list(df["k_n"]) == [0.1, 0.1, 0.5, 0.5]
    assert {"tipover", "min_fn_margin", "max_abs_en", "alpha_min", "run_id"} <= set(df.columns)
    k = s["overall"]["tipovers"]
    assert s["overall"]["tipover_rate"] == k / 4 and int(df["tipover"].sum()) == k


def test_resume_reuses_finished_runs(serial, tmp_path):
    runs = load_spec(spec()).runs
    half = run_campaign(runs[:2], tmp_path, workers=1, progress=False)
    assert half.summary["computed"] == 2
    stamps = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "runs").glob("*.json")}
    full = run_campaign(spec(), tmp_path, workers=1, progress=False)
    assert (full.summary["computed"], full.summary["reused"]) == (2, 2)
    assert {p.name: p.stat().st_mtime_ns for p in (tmp_path / "runs").glob("*.json") if p.name in stamps} == stamps
    for key in AGGREGATES:
        assert full.summary[key] == serial.summary[key]
    again = run_campaign(spec(), tmp_path, workers=1, progress=False)
    assert (again.summary["computed"], again.summary["reused"]) == (0, 4)
    fresh = run_campaign(spec(), tmp_path, workers=1, progress=False, fresh=True)
    assert fresh.summary["computed"] == 4


def test_rows_from_other_code_are_redone(serial, tmp_path):
    import shutil

    shutil.copytree(serial.out_dir / "runs", tmp_path / "runs")
    first = sorted((tmp_path / "runs").glob("*.json"))[0]
    row = json.loads(first.read_text())
    row["code"] = "0" * 16  # as if computed before the simulator changed
    first.write_text(json.dumps(row))
    again = run_campaign(spec(), tmp_path, workers=1, progress=False)
    assert (again.summary["reused"], again.summary["stale"], again.summary["computed"]) == (3, 1, 1)
    assert json.loads(first.read_text())["code"] == again.summary["code"]
    row["code"] = "0" * 16
    first.write_text(json.dumps(row))
    kept = run_campaign(spec(), tmp_path, workers=1, progress=False, reuse_stale=True)
    assert (kept.summary["reused"], kept.summary["computed"]) == (4, 0)


@pytest.fixture
def spec_file(tmp_path):
    # The Python backend: a run takes about a second, so the command can be killed between runs
    # (the compiled loop finishes this campaign within one poll of the test).
    path = tmp_path / "camp.toml"
    ref = ", ".join(f"{k} = {v}" for k, v in SHORT.items())
    path.write_text(f'[campaign]\nname = "tiny"\nscenarios = ["paper-a"]\nduration = 1.8\nseeds = [0, 1]\n'
                    f'plant = "symslide"\n[overrides]\nreference = {{ {ref} }}\n[parameters]\nk_n = [0.1, 0.5]\n')
    return path


@pytest.fixture(scope="module")
def serial_python(tmp_path_factory):
    return run_campaign(spec(plant="symslide"), tmp_path_factory.mktemp("serial-python"), workers=1, progress=False)


def test_cli_killed_then_resumed(serial_python, spec_file, tmp_path):
    serial = serial_python
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "symslide.cli", "campaign", str(spec_file), "--out", str(out), "--workers", "1",
           "--quiet", "--json", str(tmp_path / "s.json")]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    deadline = time.time() + 120
    try:
        while time.time() < deadline and proc.poll() is None:
            if len(list((out / "runs").glob("*.json"))) >= 2:
                break
            time.sleep(0.05)
        assert proc.poll() is None, f"finished before it could be killed: {proc.stderr.read().decode()}"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
    kept = {p.name: p.stat().st_mtime_ns for p in (out / "runs").glob("*.json")}
    assert 2 <= len(kept) < 4 and not (out / "summary.json").exists()
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["reused"] == len(kept) and s["computed"] == 4 - len(kept)
    mtimes = {p.name: p.stat().st_mtime_ns for p in (out / "runs").glob("*.json")}
    assert {n: m for n, m in mtimes.items() if n in kept} == kept
    for key in AGGREGATES:
        assert s[key] == json.loads(json.dumps(serial.summary[key]))


def test_dask_local_cluster_gives_the_same_aggregate(serial, tmp_path):
    distributed = pytest.importorskip("dask.distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                  silence_logs=40) as cluster:
        result = run_campaign(spec(), tmp_path, scheduler=cluster.scheduler_address, progress=False)
    s = result.summary
    assert s["scheduler"].startswith("dask tcp://") and s["computed"] == 4 and s["failed"] == 0
    for key in AGGREGATES:
        assert s[key] == serial.summary[key]
    assert [r["run_id"] for r in result.rows] == [r["run_id"] for r in serial.rows]


def test_compiled_batches_on_two_threads_give_the_same_aggregate(serial, tmp_path):
    result = run_campaign(spec(), tmp_path, workers=2, progress=False)
    assert result.summary["scheduler"].startswith("compiled closed loop")
    for key in AGGREGATES:
        assert result.summary[key] == serial.summary[key]


def test_the_python_backend_runs_on_a_local_pool(tmp_path):
    raw = spec(plant="symslide", duration=0.6)
    raw["parameters"] = {"k_n": [0.1]}
    result = run_campaign(raw, tmp_path, workers=2, progress=False)
    assert result.summary["scheduler"] == "local pool of 2"
    assert [r["status"] for r in result.rows] == ["ok", "ok"]


def test_duplicate_runs_are_rejected(tmp_path):
    raw = spec()
    raw["parameters"] = {"k_n": [0.1, 0.1]}
    with pytest.raises(CampaignError, match=r"runs 0 and 2 simulate the same thing"):
        run_campaign(raw, tmp_path, workers=1, progress=False)


def test_cli_campaign_error_exit(tmp_path, capsys):
    from symslide.cli import main

    bad = tmp_path / "bad.toml"
    bad.write_text('[campaign]\nscenarios = ["paper-a"]\n[parameters]\nk_q = [1]\n')
    assert main(["campaign", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "parameters.k_q: unknown parameter" in capsys.readouterr().err
    assert Path(tmp_path / "o").exists() is False


@pytest.mark.slow
def test_200_runs_dask_resumed_equals_local_pool(tmp_path):
    """The issue's check: >= 200 runs on a 2-worker LocalCluster, interrupted halfway and
    resumed, give the same aggregate as the local pool for the same seeds."""
    distributed = pytest.importorskip("dask.distributed")
    raw = spec(seeds=[0, 1, 2, 3], duration=1.3)
    raw["overrides"] = {"reference": {"approach_time": 0.5, "push_start": 0.5, "slide_start": 0.8, "period": 0.6,
                                      "cycles": 1}}
    raw["parameters"] = {"k_n": [0.02, 0.05, 0.1, 0.3, 0.5], "stiffness": [1e3, 3e3, 1e4, 3e4, 1e5]}
    raw["campaign"]["scenarios"] = ["paper-a", "paper-b"]
    runs = load_spec(raw).runs
    assert len(runs) == 200
    local = run_campaign(raw, tmp_path / "local", workers=2, progress=False)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                  silence_logs=40) as cluster:
        half = run_campaign(runs[::2], tmp_path / "dask", scheduler=cluster.scheduler_address, progress=False)
        assert half.summary["computed"] == 100
        full = run_campaign(raw, tmp_path / "dask", scheduler=cluster.scheduler_address, progress=False)
    assert (full.summary["computed"], full.summary["reused"], full.summary["failed"]) == (100, 100, 0)
    for key in AGGREGATES:
        assert full.summary[key] == local.summary[key]
