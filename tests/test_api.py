"""The front door, ``import symslide as ss`` (issue 19, item 1): every name resolves, each public
object has a numpy-style docstring whose Examples run (doctest), the tutorial's Python
section runs, and ``import symslide`` loads none of the heavy modules."""

from __future__ import annotations

import doctest
import re
import subprocess
import sys
from pathlib import Path

import pytest

import symslide as ss

REPO = Path(__file__).resolve().parents[1]
TUTORIAL = REPO / "docs" / "tutorial.md"


def _public_objects():
    """The front door's functions and classes, and the public methods of its result (name -> object)."""
    return {
        "symslide.load_scenario": ss.load_scenario, "symslide.simulate": ss.simulate,
        "symslide.SimulationResult": ss.SimulationResult,
        "symslide.SimulationResult.to_pandas": ss.SimulationResult.to_pandas,
        "symslide.SimulationResult.plot": ss.SimulationResult.plot,
        "symslide.read_log": ss.read_log, "symslide.write_log": ss.write_log,
        "symslide.force_angle": ss.force_angle, "symslide.sliding_friction": ss.sliding_friction,
        "symslide.Discrepancy": ss.Discrepancy, "symslide.tune": ss.tune,
        "symslide.codegen.generate": ss.codegen.generate, "symslide.data.path": ss.data.path,
        "symslide.data.virtual_experiment": ss.data.virtual_experiment,
    }


def _doctests():
    finder = doctest.DocTestFinder(recurse=False)
    tests = [t for name, obj in _public_objects().items() for t in finder.find(obj, name, globs={})]
    return tests + finder.find(ss, "symslide", globs={})


@pytest.fixture(autouse=True)
def _agg(monkeypatch):
    import matplotlib

    matplotlib.use("Agg")


@pytest.mark.parametrize("test", _doctests(), ids=lambda t: t.name)
def test_docstring_examples_run(test, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # an example that writes somewhere writes here
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    out: list[str] = []
    runner.run(test, out=out.append)
    assert runner.failures == 0, "".join(out)


#: numpy-docstring sections each object must have (default: Parameters, Returns, Examples).
SECTIONS = {"symslide.SimulationResult": ("Attributes", "Examples"), "symslide.Discrepancy": ("Parameters", "Examples"),
            "symslide.SimulationResult.to_pandas": ("Returns", "Examples"),
            "symslide.data.virtual_experiment": ("Returns", "Examples")}


@pytest.mark.parametrize("name", sorted(_public_objects()))
def test_numpy_style_docstring_with_examples(name):
    obj = _public_objects()[name]
    doc = obj.__doc__ or ""
    need = SECTIONS.get(name, ("Parameters", "Returns", "Examples"))
    missing = [s for s in need if not re.search(rf"^[ ]*{s}\n[ ]*-{{{len(s)}}}[ ]*$", doc, re.M)]
    assert not missing, f"{name}: docstring lacks the numpy section(s) {missing}"
    assert any(t.examples for t in doctest.DocTestFinder(recurse=False).find(obj, name, globs={}))


def test_every_exported_name_resolves():
    for name in ss.__all__:
        assert getattr(ss, name) is not None, name
    assert set(ss.__all__) <= set(dir(ss))
    with pytest.raises(AttributeError, match="no attribute 'nonesuch'"):
        ss.nonesuch  # noqa: B018


def test_codegen_is_callable_and_still_the_package(tmp_path):
    import symslide.codegen.generator as generator

    assert ss.codegen is sys.modules["symslide.codegen"] and callable(ss.codegen)
    assert ss.codegen.generator is generator  # the submodules stay reachable under the same name
    written = ss.codegen(tmp_path / "c", wheels=[2])
    assert (tmp_path / "c" / "symslide_controller.c") in written
    assert (tmp_path / "c" / ".symslide-manifest.json").is_file()
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "notes.txt").write_text("mine")
    with pytest.raises(ss.InputError):
        ss.codegen(tmp_path / "foreign", wheels=[2])
    with pytest.raises(generator.CodegenError):
        ss.codegen(tmp_path / "c", wheels=[7])


def test_simulate_accepts_names_scenarios_and_lists():
    sc = ss.load_scenario("paper-a")
    one = ss.simulate(sc, duration=0.2, controller="impedance")
    assert isinstance(one, ss.SimulationResult) and one.summary["controller"] == "impedance"
    runs = ss.simulate(["paper-a", sc], duration=0.2, controller="impedance")
    assert isinstance(runs, list) and len(runs) == 2
    assert all(r.summary["controller"] == "impedance" for r in runs)
    assert (runs[0].log["true_fn_1"] == one.log["true_fn_1"]).all()  # a seeded run is the same run
    python = ss.simulate((sc,), backend="python", duration=0.2)
    assert len(python) == 1 and python[0].summary["plant"] == "symslide"
    with pytest.raises(TypeError, match="scenario: expected a Scenario"):
        ss.simulate(3.0)
    with pytest.raises(ValueError, match="plant"):
        ss.simulate([sc], plant="mujoco")


def test_result_keeps_its_fields_and_tabulates_every_column():
    res = ss.simulate("paper-3wheel", duration=0.3)
    log, summary, error = res.log, res.summary, res.error  # the dataclass's fields, as before
    assert error is None and summary["status"] == "completed"
    df = res.to_pandas()
    assert list(df.columns) == [c for c in log.columns if c != "t"]
    assert (df.index.to_numpy() == log.t).all()
    fig = res.plot()
    try:
        # three wheels: three e_n differences, one line per pair
        assert len(fig.axes[1].get_lines()) == 3 + 1  # and the zero line
    finally:
        import matplotlib.pyplot as plt

        plt.close(fig)


def test_import_is_light():
    code = ("import sys, time; t = time.perf_counter(); import symslide; dt = time.perf_counter() - t; "
            "heavy = [m for m in ('numpy', 'casadi', 'scipy', 'pandas', 'matplotlib') if m in sys.modules]; "
            "print(heavy, dt)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    heavy, seconds = done.stdout.rsplit("]", 1)
    assert heavy == "[", f"import symslide loaded {heavy}]"
    assert float(seconds) < 0.5


def _tutorial_python() -> str:
    """The tutorial's section 10, "In Python": its ``python`` blocks, in order."""
    text = TUTORIAL.read_text()
    section = text[text.index("## 10. In Python"):]
    return "\n".join(re.findall(r"^```python\n(.*?)^```", section, re.S | re.M))


def test_tutorial_python_section_runs(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    source = _tutorial_python()
    assert "import symslide as ss" in source
    exec(compile(source, str(TUTORIAL), "exec"), {"__name__": "__tutorial__"})
    out = capsys.readouterr().out
    assert "force_scale" in out and "completed" in out
    import matplotlib.pyplot as plt

    plt.close("all")
