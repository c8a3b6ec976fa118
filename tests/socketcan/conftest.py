"""SocketCAN tests: the two processes on a real (virtual) CAN bus, ``vcan0``.

Where they run: inside the VM of ``tools/can_vm.py`` (``PENDULUM_HIL_IN_VM=1``), or natively on a
Linux machine with ``vcan0`` up and can-utils installed. ``tools/run_socketcan_tests`` picks one.

* Outside the VM without a usable ``vcan0``: every test here is skipped, with what is missing and
  how to run them (the ordinary ``pytest`` must pass on a machine whose kernel has no CAN).
* Inside the VM anything missing is a failure, never a skip.

The four scenarios (rig started first / controller started first / each process restarted / swing-up from
hanging with a SIGINT mid-swing) run once per session: the first three on ``vcan0``, ``vcan1`` and ``vcan2``
with their slow start-ups overlapped, then the swing-up on ``vcan3``, when those exist (the VM creates
them), else one after the other on ``vcan0``. Logs, captures
and both processes' output go to ``$PENDULUM_HIL_RESULTS/socketcan`` (the VM's writable share) or to pytest's
temporary directory.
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
MORE_CHANNELS = ("vcan1", "vcan2", "vcan3")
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
    """The buses the scenarios run on: vcan0, and vcan1 to vcan3 if they are up or (in the VM) can be made."""
    created = []
    for name in MORE_CHANNELS:
        if socketcan_problems(name) and IN_VM and not Path("/sys/class/net", name).exists():
            made = subprocess.run(f"ip link add dev {name} type vcan && ip link set up {name}",
                                  shell=True, capture_output=True, text=True)
            if made.returncode == 0:
                created.append(name)
    channels = [socketcan_bus] + [name for name in MORE_CHANNELS if not socketcan_problems(name)]
    yield channels
    for name in created:
        subprocess.run(["ip", "link", "del", "dev", name], capture_output=True)


@pytest.fixture(scope="session")
def results_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Where logs and captures go: the VM's results share, else pytest's temporary directory."""
    base = os.environ.get("PENDULUM_HIL_RESULTS")
    path = Path(base, "socketcan") if base else tmp_path_factory.mktemp("socketcan")
    path.mkdir(parents=True, exist_ok=True)
    return path


@pytest.fixture(scope="session")
def loop_runs(can_channels: list[str], results_dir: Path) -> dict:
    """The scenarios, run once: ``{"rig-first": LoopRun, "hil-first": LoopRun, "restarts": LoopRun,
    "swing-up": LoopRun}``."""
    from socketcan_harness import run_hil_first, run_restarts, run_rig_first, run_swing_up

    t0 = time.time()
    parallel = len(can_channels) >= 3
    if parallel:
        # Two balancing loops at once starve each other on the VM's two CPUs; the controllers' start-ups
        # (imports: 50-60 s each in the VM) are what overlaps. The hil-first and the restarts controllers
        # start at once on vcan1 and vcan2 and wait in IDLE; the rig-first scenario's balance window opens
        # once both are up; the hil-first rig starts once the rig-first scenario is over, the restarts rig
        # once the hil-first scenario is. (The restarted controller's start-up cannot overlap anything.)
        up_hf, go_hf, up_rs, go_rs = (threading.Event() for _ in range(4))
        with ThreadPoolExecutor(max_workers=2) as pool:
            hil_first = pool.submit(run_hil_first, can_channels[1], results_dir / "hil-first", up=up_hf, go=go_hf)
            restarts = pool.submit(run_restarts, can_channels[2], results_dir / "restarts", up=up_rs, go=go_rs)
            try:
                try:
                    runs = {"rig-first": run_rig_first(can_channels[0], results_dir / "rig-first",
                                                       after=(up_hf, up_rs))}
                finally:
                    go_hf.set()
                runs["hil-first"] = hil_first.result()
            finally:
                go_rs.set()
            runs["restarts"] = restarts.result()
        # the swing-up's two controller start-ups overlap nothing: a fourth start-up beside the three above
        # took them past HIL_START_TIMEOUT_S on a busy host, and the second comes after a SIGINT mid-swing
        runs["swing-up"] = run_swing_up(can_channels[3] if len(can_channels) > 3 else can_channels[0],
                                        results_dir / "swing-up")
    else:
        runs = {"rig-first": run_rig_first(can_channels[0], results_dir / "rig-first"),
                "hil-first": run_hil_first(can_channels[0], results_dir / "hil-first"),
                "restarts": run_restarts(can_channels[0], results_dir / "restarts"),
                "swing-up": run_swing_up(can_channels[0], results_dir / "swing-up")}
    _RUNS.update(runs, _wall=time.time() - t0, _parallel=parallel, _channels=can_channels)
    return runs


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter) -> None:
    """Print what the scenarios measured (start-up times, stop latencies), for the record."""
    if not _RUNS:
        return
    from socketcan_harness import timing_summary

    terminalreporter.section("socketcan scenarios")
    mode = f"the first three overlapped on {', '.join(_RUNS['_channels'][:3])}, then the swing-up on " \
        f"{_RUNS['_channels'][-1]}" if _RUNS["_parallel"] else "one after the other on vcan0"
    terminalreporter.write_line(f"the four scenarios, {mode}: {_RUNS['_wall']:.1f} s")
    for name in ("rig-first", "hil-first", "restarts", "swing-up"):
        run = _RUNS.get(name)
        if run is not None:
            terminalreporter.write_line(f"{name}: {timing_summary(run)}")
