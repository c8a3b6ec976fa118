"""Shared fixtures: parameter sets and designs (designs are cached: python-control is slow to import)."""

from __future__ import annotations

import functools
import importlib.util
import os
from pathlib import Path

import pytest

from hil import params
from hil.control.design import make_design


@functools.cache
def cached_design(preset: str, kind: str = "voltage", rate: float = 1000.0):
    """The design of a preset (cached across tests)."""
    return make_design(params.load(preset), kind=kind, rate=rate)


@functools.cache
def vm_rig():
    """tests/socketcan/vm_rig.py, the SocketCAN suite's slow rig (25 Hz, a 0.8 m pendulum; also read by
    tools/run_socketcan_tests), as a module: its OVERRIDES, RATE_HZ, ..."""
    spec = importlib.util.spec_from_file_location("vm_rig", Path(__file__).parent / "socketcan" / "vm_rig.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture
def default_params() -> params.RigParams:
    return params.load("default")


@pytest.fixture
def seed001() -> params.RigParams:
    return params.load("seed-001")


def _vcan_up(channel: str = "vcan0") -> bool:
    net = Path("/sys/class/net", channel)
    try:
        return int((net / "type").read_text()) == 280 and bool(int((net / "flags").read_text(), 16) & 1)
    except (OSError, ValueError):
        return False


# Without vcan here (and outside the CAN VM) the SocketCAN suite runs in the VM, delegated by
# tests/test_socketcan_suite.py; its own tests are then left out of this session rather than skipped.
SOCKETCAN_DELEGATED = os.environ.get("PENDULUM_HIL_IN_VM") != "1" and not _vcan_up()


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Leave tests/socketcan out of a session that delegates it to the VM."""
    if not SOCKETCAN_DELEGATED or not any(i.path.name == "test_socketcan_suite.py" for i in items):
        return
    socketcan_dir = Path(__file__).parent / "socketcan"
    delegated = [i for i in items if socketcan_dir in i.path.parents]
    if delegated:
        config.hook.pytest_deselected(items=delegated)
        items[:] = [i for i in items if i not in delegated]
