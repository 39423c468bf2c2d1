"""Progress reporting: a bar on a terminal, whole lines in a log (CI), silence on request."""

import doctest
import io

import pytest

from symslide import progress
from symslide.progress import LineProgress, is_terminal, progress_bar


def test_doctests_run():
    failed, attempted = doctest.testmod(progress, optionflags=doctest.ELLIPSIS)
    assert attempted > 0 and failed == 0


def test_lines_are_whole_and_monotone():
    out = io.StringIO()
    bar = LineProgress(1000, desc="closed loop x4", unit="step", step=0.25, stream=out)
    for _ in range(1000):
        bar.update(1)
    bar.set_postfix(tipovers=0, failed=2)
    bar.close()
    bar.close()  # closing twice prints the end once
    lines = out.getvalue().splitlines()
    shares = [int(line.split(":")[1].split("%")[0]) for line in lines]
    assert "\r" not in out.getvalue()
    assert shares == [0, 25, 50, 75, 100]
    assert lines[-1].endswith("tipovers=0, failed=2") and "(1000/1000 step)" in lines[-1]


def test_large_updates_print_one_line_per_jump():
    out = io.StringIO()
    bar = LineProgress(10, desc="runs", step=0.1, stream=out, initial=3)
    bar.update(6)  # 30 % -> 90 %: one line, not six
    bar.close()
    assert [line.split("(")[1].split(" ")[0] for line in out.getvalue().splitlines()] == ["3/10", "9/10", "9/10"]


def test_unknown_total_prints_start_and_end():
    out = io.StringIO()
    with LineProgress(None, desc="campaign", stream=out) as bar:
        bar.update(5)
    assert out.getvalue().splitlines() == [line for line in out.getvalue().splitlines() if "%" not in line]
    assert len(out.getvalue().splitlines()) == 2


def test_not_a_terminal_gives_lines(monkeypatch, capsys):
    monkeypatch.setattr(progress, "is_terminal", lambda stream=None: False)
    bar = progress_bar(total=2, desc="studies", unit="study")
    assert isinstance(bar, LineProgress)
    bar.update(2)
    bar.close()
    assert "studies: 100% (2/2 study)" in capsys.readouterr().err


@pytest.mark.parametrize("terminal", [True, False])
def test_disable_is_silent(monkeypatch, capsys, terminal):
    monkeypatch.setattr(progress, "is_terminal", lambda stream=None: terminal)
    bar = progress_bar(total=3, desc="x", disable=True)
    bar.update(3)
    bar.close()
    assert capsys.readouterr().err == ""


def test_is_terminal_on_files():
    assert not is_terminal(io.StringIO())


def test_short_work_with_a_minimum_interval_prints_nothing():
    out = io.StringIO()
    bar = LineProgress(100, desc="closed loop x8", stream=out, min_interval=60.0)
    for _ in range(100):
        bar.update()
    bar.close()
    assert out.getvalue() == ""


def test_a_minimum_interval_spaces_the_lines(monkeypatch):
    clock = iter(range(0, 10_000, 4))  # every call to the clock: 4 s later
    monkeypatch.setattr(progress.time, "perf_counter", lambda: float(next(clock)))
    out = io.StringIO()
    bar = LineProgress(10, desc="runs", stream=out, min_interval=10.0)
    for _ in range(10):
        bar.update()
    bar.close()
    lines = out.getvalue().splitlines()
    assert 1 <= len(lines) <= 5 and lines[-1].startswith("runs: 100%")
