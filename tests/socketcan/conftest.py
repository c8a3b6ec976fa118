"""SocketCAN tests: the two processes on a real (virtual) CAN bus, ``vcan0``.

Where they run: inside the VM of ``tools/can_vm.py`` (``PENDULUM_HIL_IN_VM=1``), or natively on a
Linux machine with ``vcan0`` up and can-utils installed. ``tools/run_socketcan_tests`` picks one.

* Outside the VM without a usable ``vcan0``: every test here is skipped, with what is missing and
  how to run them (the ordinary ``pytest`` must pass on a machine whose kernel has no CAN).
* Inside the VM anything missing is a failure, never a skip.

The two scenarios (rig started first / controller started first) run once per session: on
``vcan0`` and ``vcan1`` with their slow start-ups overlapped when both exist (the VM creates
``vcan1``), else one after the other on ``vcan0``. Logs, captures and both processes' output go
to ``$PENDULUM_HIL_RESULTS/socketcan`` (the VM's writable share) or to pytest's temporary directory.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

IN_VM = os.environ.get("PENDULUM_HIL_IN_VM") == "1"
CHANNEL = "vcan0"
SECOND_CHANNEL = "vcan1"
ARPHRD_CAN = 280
HOW_TO_RUN = ("to run them use tools/run_socketcan_tests (it boots a small VM with vcan0 when this kernel has no "
              "CAN), or bring vcan0 up first: sudo tools/vcan-up; can-utils provides candump/cansend")

_RUNS: dict = {}


def socketcan_problems(channel: str) -> list[str]:
    """What stops the SocketCAN tests on this machine (empty when nothing does)."""
    if not sys.platform.startswith("linux"):
        return [f"SocketCAN needs Linux (this is {sys.platform})"]
    problems = []
    net = Path("/sys/class/net", channel)
    if not net.exists():
        problems.append(f"no network interface {channel} (the kernel has no CAN, or vcan0 was never created)")
    else:
        kind = int((net / "type").read_text())
        flags = int((net / "flags").read_text(), 16)
        if kind != ARPHRD_CAN:
            problems.append(f"{channel} is not a CAN interface (type {kind})")
        elif not flags & 0x1:
            problems.append(f"{channel} is down (ip link set up {channel})")
        else:
            try:
                with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as s:
                    s.bind((channel,))
            except OSError as err:
                problems.append(f"cannot open a CAN_RAW socket on {channel}: {err} (module can_raw)")
    problems += [f"{tool} not found (Debian package can-utils)" for tool in ("candump", "cansend")
                 if shutil.which(tool) is None]
    return problems


@pytest.fixture(scope="session", autouse=True)
def socketcan_bus() -> str:
    """``vcan0``, usable; a skip outside the VM (with what is missing), a failure inside it."""
    problems = socketcan_problems(CHANNEL)
    if problems:
        message = "SocketCAN tests cannot run: " + "; ".join(problems)
        if IN_VM:
            pytest.fail(message + " (inside the CAN VM, where vcan0 must exist)", pytrace=False)
        pytest.skip(f"{message}; {HOW_TO_RUN}")
    return CHANNEL


@pytest.fixture(scope="session")
def can_channels(socketcan_bus: str) -> Iterator[list[str]]:
    """The buses the scenarios run on: vcan0, and vcan1 if it is up or (in the VM) can be made."""
    created = False
    if socketcan_problems(SECOND_CHANNEL) and IN_VM and not Path("/sys/class/net", SECOND_CHANNEL).exists():
        made = subprocess.run(f"ip link add dev {SECOND_CHANNEL} type vcan && ip link set up {SECOND_CHANNEL}",
                              shell=True, capture_output=True, text=True)
        created = made.returncode == 0
    channels = [socketcan_bus] + ([SECOND_CHANNEL] if not socketcan_problems(SECOND_CHANNEL) else [])
    yield channels
    if created:
        subprocess.run(["ip", "link", "del", "dev", SECOND_CHANNEL], capture_output=True)


@pytest.fixture(scope="session")
def results_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Where logs and captures go: the VM's results share, else pytest's temporary directory."""
    base = os.environ.get("PENDULUM_HIL_RESULTS")
    path = Path(base, "socketcan") if base else tmp_path_factory.mktemp("socketcan")
    path.mkdir(parents=True, exist_ok=True)
    return path


@pytest.fixture(scope="session")
def loop_runs(can_channels: list[str], results_dir: Path) -> dict:
    """Both scenarios, run once: ``{"rig-first": LoopRun, "hil-first": LoopRun}``."""
    from socketcan_harness import run_hil_first, run_rig_first

    t0 = time.time()
    if len(can_channels) >= 2:
        # Two balancing loops at once starve each other on the VM's two CPUs; the controllers' start-ups
        # (imports: 30-40 s each in the VM) are what overlaps. The hil-first controller starts at once on
        # vcan1 and waits in IDLE; the rig-first scenario's balance window opens once that controller is
        # up; the hil-first rig starts once the rig-first scenario is over.
        up, go = threading.Event(), threading.Event()
        with ThreadPoolExecutor(max_workers=1) as pool:
            later = pool.submit(run_hil_first, can_channels[1], results_dir / "hil-first", up=up, go=go)
            try:
                runs = {"rig-first": run_rig_first(can_channels[0], results_dir / "rig-first", after=up)}
            finally:
                go.set()
            runs["hil-first"] = later.result()
    else:
        runs = {"rig-first": run_rig_first(can_channels[0], results_dir / "rig-first"),
                "hil-first": run_hil_first(can_channels[0], results_dir / "hil-first")}
    _RUNS.update(runs, _wall=time.time() - t0, _parallel=len(can_channels) >= 2)
    return runs


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter) -> None:
    """Print what the scenarios measured (start-up times, stop latencies), for the record."""
    if not _RUNS:
        return
    from socketcan_harness import timing_summary

    terminalreporter.section("socketcan scenarios")
    mode = "overlapped on vcan0 and vcan1" if _RUNS["_parallel"] else "one after the other on vcan0"
    terminalreporter.write_line(f"both scenarios {mode}: {_RUNS['_wall']:.1f} s")
    for name in ("rig-first", "hil-first"):
        run = _RUNS.get(name)
        if run is not None:
            terminalreporter.write_line(f"{name}: {timing_summary(run)}")
