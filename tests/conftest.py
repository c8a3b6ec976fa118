"""Shared fixtures: parameter sets and designs (designs are cached: python-control is slow to import)."""

from __future__ import annotations

import functools

import pytest

from hil import params
from hil.design import make_design


@functools.cache
def cached_design(preset: str, kind: str = "voltage", rate: float = 1000.0):
    """The design of a preset (cached across tests)."""
    return make_design(params.load(preset), kind=kind, rate=rate)


@pytest.fixture
def default_params() -> params.RigParams:
    return params.load("default")


@pytest.fixture
def seed001() -> params.RigParams:
    return params.load("seed-001")
