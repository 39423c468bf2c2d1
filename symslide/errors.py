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
"""

from __future__ import annotations

__all__ = [
    "EXIT_OK", "EXIT_RUN_FAILED", "EXIT_BAD_INPUT", "EXIT_INTERRUPTED",
    "SymslideError", "InputError", "OutputError", "RunError", "SymslideWarning", "PlausibilityWarning",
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
