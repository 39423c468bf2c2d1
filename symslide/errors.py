"""symslide's error hierarchy and its exit codes.

Every error symslide raises on purpose derives from :class:`SymslideError`; the command line
(``symslide.cli.main``) turns one into a single line on stderr and the exit code its class
names:

==========  ===================================================================================
exit code   meaning
==========  ===================================================================================
0           success
1           the run failed (:class:`RunError`: a diverged simulation, a solver or compiler
            failure, a failed verification or study)
2           bad input (:class:`InputError`: a file, a value or an option that cannot be used;
            the message names it)
130         interrupted (Ctrl-C)
==========  ===================================================================================

Input errors are also :class:`ValueError` (and run errors :class:`RuntimeError`), so code that
caught the library's errors by those builtins keeps working.

Warnings about values far outside the platform's class (a wheel distance of metres, a vehicle
of tonnes) are :class:`PlausibilityWarning`: the input is used, but probably is not what was
meant.

The checks every input file shares live here too, so that each names bad input the same way:
:func:`read_toml` (the file), :func:`check_tables` and :func:`check_keys` (its tables and keys,
with a "did you mean" for a misspelt one) and :func:`finite_number` (a value).
"""

from __future__ import annotations

import copy
import difflib
import math
import tomllib
from pathlib import Path
from typing import Any, Collection, Mapping

__all__ = [
    "EXIT_OK", "EXIT_RUN_FAILED", "EXIT_BAD_INPUT", "EXIT_INTERRUPTED",
    "SymslideError", "InputError", "OutputError", "RunError", "SymslideWarning", "PlausibilityWarning",
    "did_you_mean", "check_keys", "check_tables", "read_toml", "read_tables", "finite_number",
]

EXIT_OK = 0
EXIT_RUN_FAILED = 1
EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130


class SymslideError(Exception):
    """Base of every error symslide raises on purpose; ``exit_code`` is what the CLI returns."""

    exit_code: int = EXIT_RUN_FAILED


class InputError(SymslideError, ValueError):
    """Bad input: a file, value or option that cannot be used; the message names it (exit 2)."""

    exit_code = EXIT_BAD_INPUT


class OutputError(InputError):
    """An output path that cannot be written, or a folder that holds files symslide did not write."""


class RunError(SymslideError, RuntimeError):
    """The input was accepted but the run failed: divergence, solver, compiler, verification (exit 1)."""

    exit_code = EXIT_RUN_FAILED


class SymslideWarning(UserWarning):
    """Base of symslide's warnings."""


class PlausibilityWarning(SymslideWarning):
    """A value far outside the class of platform the model describes (used, but likely a mistake)."""


# --- the checks every input file shares -------------------------------------------------------


def did_you_mean(name: object, known: Collection[object]) -> str:
    """Return ``"; did you mean 'x'?"`` for the known name closest to ``name``, or ``""``."""
    close = difflib.get_close_matches(str(name), [str(k) for k in known], n=1)
    return f"; did you mean {close[0]!r}?" if close else ""


def check_keys(table: Mapping[str, Any], known: Collection[str], where: str, label: str,
               error: type[Exception] = InputError) -> None:
    """Refuse a key of ``table`` that is not in ``known``.

    The message names the file, the key as ``label.key``, the keys known in ``[label]`` and
    the closest of them: ``"f.toml: contact.stifness: unknown key; known in [contact]: [...];
    did you mean 'stiffness'?"``.
    """
    bad = sorted(set(table) - set(known))
    if bad:
        raise error(f"{where}: {label}.{bad[0]}: unknown key; known in [{label}]: {sorted(known)}"
                    f"{did_you_mean(bad[0], known)}")


def check_tables(raw: Mapping[str, Any], tables: Mapping[str, Collection[str] | None], where: str,
                 error: type[Exception] = InputError) -> None:
    """Check a parsed TOML file: only the sections of ``tables``, each a table of its known keys.

    Parameters
    ----------
    raw : mapping
        The parsed file.
    tables : mapping
        Section name -> the keys allowed in it (None: any key, checked by the caller).
    where : str
        The file (or the name of a dict input), first in every message.
    error : type
        The exception raised (an :class:`InputError` subclass of the caller's).

    Raises
    ------
    error
        Naming the file, the unknown section, or the section and key (with a "did you mean").
    """
    unknown = sorted(set(raw) - set(tables))
    if unknown:
        raise error(f"{where}: unknown section(s) {unknown}; known: {sorted(tables)}"
                    f"{did_you_mean(unknown[0], tables)}")
    for name, keys in tables.items():
        table = raw.get(name, {})
        if not isinstance(table, Mapping):
            raise error(f"{where}: {name}: must be a table, got {type(table).__name__}")
        if keys is not None:
            check_keys(table, keys, where, name, error)


def read_toml(path: str | Path, what: str, error: type[Exception] = InputError) -> dict[str, Any]:
    """Parse the TOML file ``path`` (a ``what``: "campaign spec", "mapping file", ...).

    Raises ``error`` naming the file if it does not exist, is a folder, is not UTF-8 text or is
    not valid TOML.
    """
    path = Path(path)
    if path.is_dir():
        raise error(f"{path}: is a folder, expected a {what}")
    if not path.is_file():
        raise error(f"{path}: no such {what}")
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{path}: not valid TOML: {exc}") from None
    except UnicodeDecodeError as exc:
        raise error(f"{path}: not UTF-8 text (TOML is UTF-8) at byte {exc.start}") from None


def read_tables(source: Any, what: str, name: str | None = None,
                error: type[Exception] = InputError) -> tuple[dict[str, Any], str]:
    """Return the tables of a TOML input given as a file or as dicts, and its name for messages.

    ``source`` is a path (read with :func:`read_toml`) or the parsed tables (deep-copied, so the
    caller's dicts are never changed); ``name`` names a dict input (default ``<what>``).
    """
    if isinstance(source, (str, Path)):
        return read_toml(source, what, error), str(source)
    return copy.deepcopy(dict(source)), name or f"<{what}>"


def finite_number(name: str, value: Any, error: type[Exception] = InputError) -> float:
    """Return ``value`` as a finite float; raise ``error`` naming ``name`` if it is not one."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise error(f"{name}: expected a number, got {value!r}") from None
    if not math.isfinite(number):
        raise error(f"{name}: must be finite, got {value!r}")
    return number
