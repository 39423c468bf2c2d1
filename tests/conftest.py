"""Shared fixtures: the derivations' programs, built once per test session."""

import runpy
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DERIVATIONS = ("force_angle", "planar", "spatial", "control")


@pytest.fixture(scope="session")
def derivations():
    """name -> Derivation object (programs and casadi functions), as `symslide derive` builds them."""
    return {name: runpy.run_path(str(REPO / "derivations" / f"{name}.py"))["derivation"]()
            for name in DERIVATIONS}
