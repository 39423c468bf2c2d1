"""Progress on long work: a bar on a terminal, plain one-line updates in a log.

A tqdm bar redraws itself with carriage returns, which a CI log or a file keeps as one endless
line. `progress_bar` returns the bar only when standard error is a terminal; otherwise a
`LineProgress` that prints a short complete line at 0 %, every `step` of the total and at the end.
Both take the same calls (`update`, `set_postfix_str`, `close`, use as a context manager).
"""

from __future__ import annotations

import sys
import time
from typing import IO, Any

__all__ = ["LineProgress", "progress_bar", "is_terminal"]


def is_terminal(stream: IO[str] | None = None) -> bool:
    """Return whether `stream` (standard error by default) is an interactive terminal."""
    stream = sys.stderr if stream is None else stream
    isatty = getattr(stream, "isatty", None)
    try:
        return bool(isatty and isatty())
    except ValueError:  # a closed stream
        return False


class LineProgress:
    """Progress written as whole lines: ``desc: 40% (400/1000 run) 3.2 s``.

    Parameters
    ----------
    total : float or None
        The amount of work; None prints only the start and the end.
    desc : str
        What is being done, at the start of each line.
    unit : str
        The unit of `total`.
    initial : float
        Work already done (for example runs reused on resume).
    step : float
        Fraction of `total` between two lines.
    stream : file-like, optional
        Where the lines go (standard error by default).
    min_interval : float
        Seconds between two lines at the least; with more than 0, work shorter than that prints
        nothing (a loop that runs a thousand short batches does not print a thousand lines).
    """

    def __init__(self, total: float | None, desc: str = "", unit: str = "it", initial: float = 0,
                 step: float = 0.1, stream: IO[str] | None = None, min_interval: float = 0.0) -> None:
        self.total = total
        self.desc = desc
        self.unit = unit
        self.n = initial
        self.step = step
        self.stream = sys.stderr if stream is None else stream
        self.postfix = ""
        self.started = time.perf_counter()
        self.next_fraction = step
        self.closed = False
        self.min_interval = min_interval
        self.printed_at: float | None = None
        if min_interval <= 0:
            self.write_line()

    def write_line(self) -> None:
        """Print the state now, as one line."""
        elapsed = time.perf_counter() - self.started
        done = f"{self.n:g}" if self.total is None else f"{self.n:g}/{self.total:g}"
        share = "" if not self.total else f" {100.0 * self.n / self.total:.0f}%"
        extra = f" {self.postfix}" if self.postfix else ""
        print(f"{self.desc}:{share} ({done} {self.unit}) {elapsed:.1f} s{extra}", file=self.stream, flush=True)
        self.printed_at = time.perf_counter()

    def due(self) -> bool:
        """Return whether `min_interval` has passed since the last line (or the start)."""
        last = self.started if self.printed_at is None else self.printed_at
        return time.perf_counter() - last >= self.min_interval

    def update(self, n: float = 1) -> None:
        """Add `n` to the work done; print a line each time another `step` of the total is done."""
        self.n += n
        if not self.total:
            return
        if self.n / self.total >= self.next_fraction and self.n < self.total:
            if self.due():
                self.write_line()
            while self.next_fraction <= self.n / self.total:
                self.next_fraction += self.step

    def set_postfix_str(self, text: str, refresh: bool = True) -> None:
        """Show `text` after the counts on the following lines."""
        self.postfix = text

    def set_postfix(self, refresh: bool = True, **values: Any) -> None:
        """Show ``key=value`` pairs after the counts on the following lines."""
        self.postfix = ", ".join(f"{k}={v}" for k, v in values.items())

    def close(self) -> None:
        """Print the final line (once)."""
        if not self.closed:
            self.closed = True
            if self.printed_at is not None or self.due():
                self.write_line()

    def __enter__(self) -> "LineProgress":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def progress_bar(total: float | None = None, desc: str = "", unit: str = "it", *, initial: float = 0,
                 leave: bool = True, unit_scale: bool = False, disable: bool = False,
                 min_interval: float = 0.0) -> Any:
    """Return a tqdm bar on a terminal, a `LineProgress` elsewhere, or a silent one if `disable`.

    Parameters
    ----------
    total : float or None
        The amount of work.
    desc, unit : str
        What is being done, and in what unit it is counted.
    initial : float
        Work already done.
    leave : bool
        Keep the finished bar on the terminal (tqdm's `leave`).
    unit_scale : bool
        Let tqdm write large counts with SI prefixes.
    disable : bool
        Show nothing (the object still accepts every call).
    min_interval : float
        Off a terminal: seconds between two lines at the least (see `LineProgress`).

    Returns
    -------
    tqdm.tqdm or LineProgress

    Examples
    --------
    >>> import io
    >>> out = io.StringIO()
    >>> bar = LineProgress(4, desc="runs", unit="run", step=0.5, stream=out)
    >>> for _ in range(4):
    ...     bar.update()
    >>> bar.close()
    >>> [line.split(")")[0] for line in out.getvalue().splitlines()]
    ['runs: 0% (0/4 run', 'runs: 50% (2/4 run', 'runs: 100% (4/4 run']
    """
    from tqdm import tqdm

    if disable or is_terminal():
        return tqdm(total=total, desc=desc, unit=unit, initial=initial, leave=leave, unit_scale=unit_scale,
                    disable=disable)
    return LineProgress(total, desc=desc, unit=unit, initial=initial, min_interval=min_interval)
