"""Fixtures shared by the whole suite (helpers live in :mod:`tests.support`)."""

from __future__ import annotations

import sys

import pytest


@pytest.fixture
def python_exe() -> str:
    return sys.executable
