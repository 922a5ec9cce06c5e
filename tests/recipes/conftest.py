"""Fixtures of the recipe tests: the recipe's modules, imported from ``recipes/``."""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

import pytest

RECIPES = Path(__file__).resolve().parents[2] / "recipes"


def _from_recipes(*names: str):
    """Imports ``names`` with the recipes folder on ``sys.path`` while the fixture is in use."""
    sys.path.insert(0, str(RECIPES))
    try:
        modules = tuple(importlib.import_module(name) for name in names)
        yield modules[0] if len(modules) == 1 else modules
    finally:
        sys.path.remove(str(RECIPES))


@pytest.fixture(scope="module")
def recipe():
    """The ``continual_soc`` recipe module."""
    yield from _from_recipes("continual_soc")


@pytest.fixture(scope="module")
def utils():
    """The recipe's builders and helpers (updaters, logger, files), ``continual_soc_utils``."""
    yield from _from_recipes("continual_soc_utils")


@pytest.fixture(scope="module")
def schema():
    """The recipe's config schema and its checks (``validate_config``), ``continual_soc_schema``."""
    yield from _from_recipes("continual_soc_schema")
