"""Fixtures of the recipe tests: the recipe's modules, imported from ``recipes/``."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

RECIPES = Path(__file__).resolve().parents[2] / "recipes"


@pytest.fixture(scope="module")
def recipe():
    """The ``continual_soc`` recipe module (its folder on ``sys.path`` while in use)."""
    sys.path.insert(0, str(RECIPES))
    try:
        import continual_soc

        yield continual_soc
    finally:
        sys.path.remove(str(RECIPES))


@pytest.fixture(scope="module")
def utils():
    """The recipe's builders and updaters: ``(continual_soc_utils, continual_soc_updaters)``."""
    sys.path.insert(0, str(RECIPES))
    try:
        import continual_soc_updaters
        import continual_soc_utils

        yield continual_soc_utils, continual_soc_updaters
    finally:
        sys.path.remove(str(RECIPES))
