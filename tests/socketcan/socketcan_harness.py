"""Harness of the SocketCAN tests: the two processes, a candump capture, cansend injection, a bus monitor.

A *scenario* runs ``firmware-sim`` and ``hil run`` as two processes on one vcan interface, with
``candump -L`` recording everything from before either process starts, and a python-can monitor in
this process that the script watches to know when to act (balanced, watchdog tripped, ...). It never
raises: whatever it could not do is recorded in :attr:`LoopRun.failure`, and the tests assert on what
was recorded (the capture, both processes' ``--json`` output and exit codes, the event times).

Every process is started with :class:`subprocess.Popen` and stopped by its own PID in ``finally``.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import pytest

from hil import params as params_mod
from hil.node.rig_io import calibrate
from hil.protocol import DriverStatus, EncoderSample, Heartbeat, MotorCommand, NodeState, default_codec

CODEC = default_codec()
IDS = CODEC.ids
HIL_IDS = frozenset({IDS["MotorCommand"], IDS["HeartbeatHil"]})
RIG_IDS = frozenset({IDS["EncoderSample"], IDS["DriverStatus"], IDS["HeartbeatEncoder"], IDS["HeartbeatDriver"]})
ID_KIND = {i: name for name, i in IDS.items()}
COUNTER_BITS = {"MotorCommand": 4, "EncoderSample": 8, "DriverStatus": 4,
                "HeartbeatHil": 8, "HeartbeatEncoder": 8, "HeartbeatDriver": 8}
UNRELATED_ID = 0x555  # not in the DBC: no process may receive it (kernel filters)
MARKER_ID = 0x7FF  # sent once before anything starts: proves candump recorded from the beginning

# The loop rate the emulated VM sustains, the slower rig and the supervision times scaled to it: vm_rig.py.
# Both processes get the same overrides: one rig definition.
from vm_rig import OVERRIDES, RATE_HZ, STALE_TIME_S, WATCHDOG_S  # noqa: E402

SUITE_PARAMS = params_mod.load("default", list(OVERRIDES))  # the calibration a bus observer reads samples with

# The emulated VM runs Python ~18x slower and pauses processes for 10-100 ms thousands of times a
# minute; with the 5 ms default the simulated rig would pause through each and run in slow motion
# against the controller's real time. 50 ms: short pauses are physics, long ones still freeze the world.
RIG_STALL_GAP_S = 0.05
BALANCE_S = 6.0  # balanced time the scenario waits for before stopping a process (>= 5 s required)
RESTART_BALANCE_S = 3.0  # the restarts scenario: balanced this long before each stop
INJECT_AFTER_S = 3.0  # injections start this long into the balance
AFTER_INJECTIONS_S = 2.5  # and the balance goes on at least this long after the last one
HIL_START_TIMEOUT_S = float(os.environ.get("PENDULUM_HIL_START_TIMEOUT", "240"))  # imports take ~40 s in the VM
RIG_START_TIMEOUT_S = 90.0
# The swing-up scenario: the swing the controller is stopped in (SIGINT) SWING_AFTER_S after the driver is
# first seen driven with the pendulum more than SWING_FAR_RAD from upright (|applied| > SWING_VOLTS_V); the new
# controller must hold the pendulum within UPRIGHT_RAD of upright for UPRIGHT_HOLD_S, within SWING_UP_TIMEOUT_S
# of its first heartbeat (the swing takes 12-15 s in lock-step; vm_rig.py).
SWING_AFTER_S = 2.0
SWING_FAR_RAD = 1.0
SWING_VOLTS_V = 0.5
UPRIGHT_RAD = 0.05
UPRIGHT_HOLD_S = 3.0
SWING_UP_TIMEOUT_S = 120.0
# As root (the VM), the two processes' loops run SCHED_FIFO: the controller's start-up, the test's own
# listeners and the other scenario's idle controller must not preempt them (the emulated VM has 2 CPUs).
REALTIME = os.geteuid() == 0 and os.environ.get("PENDULUM_HIL_SOCKETCAN_FIFO", "1") != "0"
RIG_FIFO, HIL_FIFO = 20, 10


@dataclass(frozen=True)
class Frame:
    """One frame on the bus: kernel receive time [s, CLOCK_REALTIME], 11-bit ID, payload."""

    t: float
    id: int
    data: bytes

    @property
    def kind(self) -> str:
        """The DBC message name, or ``0xNNN``."""
        return ID_KIND.get(self.id, f"0x{self.id:03X}")

    def record(self) -> Any:
        """The project's decode of this frame (raises ``ProtocolError`` when it is not a valid frame of ours)."""
        return CODEC.decode(self.id, self.data)


def parse_candump_log(path: Path) -> tuple[list[Frame], list[str]]:
    """Frames of a ``candump -L`` capture, and its other lines (e.g. ``-d`` drop reports)."""
    frames, other = [], []
    for line in path.read_text().splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[0].startswith("(") and "#" in parts[2]:
            ident, _, payload = parts[2].partition("#")
            frames.append(Frame(float(parts[0].strip("()")), int(ident, 16), bytes.fromhex(payload)))
        elif line.strip():
            other.append(line)
    return frames, other


def console_script(name: str) -> list[str]:
    """The installed entry point ``name`` (next to this Python: a pyenv shim costs ~9 s in the VM)."""
    beside = Path(sys.executable).with_name(name)
    if beside.is_file() and os.access(beside, os.X_OK):
        return [str(beside)]
    found = shutil.which(name)
    if found:
        return [found]
    module = {"hil": "hil.cli.main", "firmware-sim": "firmware_sim.cli"}[name]
    return [sys.executable, "-m", module]


def child_env() -> dict[str, str]:
    """Environment of the two processes: hermetic python-can, one BLAS thread, no GUI backend."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}
    env.update(OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MPLBACKEND="Agg", PYTHONFAULTHANDLER="1")
    return env


class Proc:
    """A child process with stdout/stderr in files; stopped by PID only."""

    def __init__(self, name: str, argv: list[str], outdir: Path) -> None:
        self.name, self.argv = name, argv
        self.stdout_path, self.stderr_path = outdir / f"{name}.stdout", outdir / f"{name}.stderr"
        (outdir / f"{name}.argv").write_text(" ".join(argv) + "\n")
        self._out, self._err = self.stdout_path.open("wb"), self.stderr_path.open("wb")
        self.started = time.time()
        self.popen = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=self._out, stderr=self._err,
                                      env=child_env())
        self.returncode: int | None = None
        self.ended: float | None = None
        self.signalled: str | None = None
        self.cpu_at_signal: float | None = None

    @property
    def pid(self) -> int:
        """The child's PID."""
        return self.popen.pid

    def alive(self) -> bool:
        """True while the child runs."""
        return self.popen.poll() is None

    def own_words(self) -> str:
        """How the child said it ended: the ``outcome`` (or ``reason``) of its JSON summary, else its last
        stderr line; empty when it said nothing."""
        self._out.flush()
        self._err.flush()
        with contextlib.suppress(OSError, ValueError):
            summary = json.loads(self.stdout_path.read_text())
            if isinstance(summary, dict) and (summary.get("outcome") or summary.get("reason")):
                return str(summary.get("outcome") or summary.get("reason"))
        with contextlib.suppress(OSError):
            lines = [line for line in self.stderr_path.read_text(errors="replace").splitlines() if line.strip()]
            if lines:
                return lines[-1].strip()
        return ""

    def cpu_seconds(self) -> float | None:
        """User + system CPU time the child has used so far [s] (Linux ``/proc``), None when gone."""
        try:
            stat = Path(f"/proc/{self.pid}/stat").read_text()
        except OSError:
            return None
        ticks = stat.rsplit(")", 1)[1].split()
        return (int(ticks[11]) + int(ticks[12])) / os.sysconf("SC_CLK_TCK")

    def signal(self, sig: signal.Signals) -> float:
        """Send ``sig`` to this child (by PID); returns the time it was sent."""
        t = time.time()
        self.cpu_at_signal = self.cpu_seconds()
        if self.alive():
            self.signalled = sig.name
            self.popen.send_signal(sig)
        return t

    def wait(self, timeout: float) -> int | None:
        """Wait for the exit; None on timeout."""
        try:
            self.returncode = self.popen.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            return None
        self.ended = self.ended or time.time()
        return self.returncode

    def stop(self, grace: float = 10.0) -> int:
        """SIGTERM, then SIGKILL after ``grace`` s; always reaps; closes the output files."""
        if self.alive():
            self.signal(signal.SIGTERM)
            if self.wait(grace) is None:
                self.signal(signal.SIGKILL)
        rc = self.popen.wait()
        self.returncode = rc
        self.ended = self.ended or time.time()
        self._out.close()
        self._err.close()
        return rc

    def stdout(self) -> str:
        """What the child printed on stdout."""
        return self.stdout_path.read_text(errors="replace")

    def stderr(self) -> str:
        """What the child printed on stderr."""
        return self.stderr_path.read_text(errors="replace")

    def json(self) -> dict[str, Any] | None:
        """The ``--json`` document printed on stdout, or None."""
        text = self.stdout().strip()
        if not text:
            return None
        try:
            return json.loads(text[text.index("{"):])
        except ValueError:
            return None


class Monitor:
    """A python-can SocketCAN listener in this process: every frame, decoded where it is ours."""

    def __init__(self, channel: str) -> None:
        watched = (MARKER_ID, IDS["HeartbeatHil"], IDS["DriverStatus"], IDS["EncoderSample"])  # what scripts wait on
        self.bus = can.Bus(interface="socketcan", channel=channel, ignore_config=True, receive_own_messages=False,
                           can_filters=[{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in watched])
        self.frames: list[tuple[Frame, Any]] = []
        self.errors: list[str] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"monitor-{channel}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(timeout=0.1)
            except can.CanError as err:  # the interface taken down on purpose: report it, keep listening
                self.errors.append(str(err))
                time.sleep(0.05)
                continue
            if msg is None or msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
                continue
            frame = Frame(msg.timestamp, msg.arbitration_id, bytes(msg.data))
            rec, _ = CODEC.classify(msg)
            with self._lock:
                self.frames.append((frame, rec))

    def snapshot(self, since: int = 0) -> list[tuple[Frame, Any]]:
        """Frames received so far (from index ``since``)."""
        with self._lock:
            return self.frames[since:]

    def latest(self, record_type: type, node: str | None = None) -> Any:
        """The newest decoded record of ``record_type`` (of heartbeat ``node``), or None."""
        with self._lock:
            for _, rec in reversed(self.frames):
                if isinstance(rec, record_type) and (node is None or rec.node == node):
                    return rec
        return None

    def wait_for(self, predicate: Callable[[Frame, Any], bool], timeout: float, *, since: int = 0,
                 alive: Callable[[], bool] = lambda: True) -> Frame | None:
        """The first frame from index ``since`` for which ``predicate(frame, record)``; None on timeout.

        Gives up early when ``alive()`` turns false (the process we wait for has died).
        """
        deadline = time.monotonic() + timeout
        index = since
        while True:
            for frame, rec in self.snapshot(index):
                index += 1
                if predicate(frame, rec):
                    return frame
            if time.monotonic() > deadline or not alive():
                return None
            time.sleep(0.02)

    def __len__(self) -> int:
        with self._lock:
            return len(self.frames)

    def close(self) -> None:
        """Stop the thread and release the socket."""
        self._stop.set()
        self._thread.join(timeout=5)
        self.bus.shutdown()


def heartbeat_in(node: str, *states: NodeState) -> Callable[[Frame, Any], bool]:
    """Predicate: a heartbeat of ``node`` in one of ``states`` (any state when none given)."""
    return lambda f, rec: isinstance(rec, Heartbeat) and rec.node == node and (not states or rec.state in states)


@dataclass
class LoopRun:
    """Everything one scenario recorded."""

    channel: str
    order: str  # "rig-first" or "hil-first"
    outdir: Path
    injected: list[Frame] = field(default_factory=list)
    events: dict[str, float] = field(default_factory=dict)
    capture: list[Frame] = field(default_factory=list)
    capture_other_lines: list[str] = field(default_factory=list)
    hil_json: dict[str, Any] | None = None
    rig_json: dict[str, Any] | None = None
    hil_rc: int | None = None
    rig_rc: int | None = None
    hil_stderr: str = ""
    rig_stderr: str = ""
    hil_stdout: str = ""
    failure: str | None = None
    notes: list[str] = field(default_factory=list)
    # every process of the scenario by its key (``hil``, ``rig``, ``hil2``, ...): rc, json, stdout, stderr
    outputs: dict[str, dict[str, Any]] = field(default_factory=dict)

    # -- views of the capture ----------------------------------------------------------------------
    def split_capture(self) -> tuple[list[Frame], list[Frame]]:
        """(loop frames, injected frames found in the capture): each injection matched to one frame.

        An injected frame is the first frame with its ID and bytes after the ``cansend`` started (an
        injected duplicate of a real sample has the real one's bytes, but comes after it).
        """
        pending = list(self.injected)
        loop, found = [], []
        for f in self.capture:
            match = next((i for i in pending if i.id == f.id and i.data == f.data and f.t >= i.t - 0.001), None)
            if match is not None:
                pending.remove(match)
                found.append(f)
            else:
                loop.append(f)
        return loop, found

    @property
    def loop_frames(self) -> list[Frame]:
        """Frames the two processes sent (the capture without the injected frames)."""
        return self.split_capture()[0]

    def frames_of(self, kind: str) -> list[Frame]:
        """Loop frames of one DBC message."""
        i = IDS[kind]
        return [f for f in self.loop_frames if f.id == i]

    def decoded(self, kind: str) -> list[tuple[Frame, Any]]:
        """(frame, record) of one DBC message's loop frames."""
        return [(f, f.record()) for f in self.frames_of(kind)]

    def decoded_between(self, kind: str, t0: float, t1: float) -> list[tuple[Frame, Any]]:
        """(frame, record) of one DBC message's loop frames with t0 < t < t1."""
        return [(f, rec) for f, rec in self.decoded(kind) if t0 < f.t < t1]

    def first(self, ids: frozenset[int]) -> Frame:
        """The first loop frame with one of ``ids``."""
        return next(f for f in self.loop_frames if f.id in ids)

    def describe(self) -> str:
        """Where to look: the output directory and the processes' stderr tails."""
        tail = "\n".join(f"  {name} stderr: ...{text[-600:]}" for name, text in
                         (("hil", self.hil_stderr), ("firmware-sim", self.rig_stderr)) if text.strip())
        return f"{self.order} on {self.channel}, logs in {self.outdir}" + (f"\n{tail}" if tail else "")


class Scenario:
    """The parts of one scenario's run: capture, monitor, the processes, injection."""

    def __init__(self, run: LoopRun) -> None:
        self.run = run
        self.procs: dict[str, Proc] = {}
        self.candump: subprocess.Popen | None = None
        self.monitor: Monitor | None = None

    # -- bus -------------------------------------------------------------------------------------------
    def open_bus(self) -> None:
        """candump from the very start, the monitor, and a marker frame both must see."""
        run = self.run
        self._capture_file = (run.outdir / "candump.log").open("wb")
        # -D: go on when the interface goes down (the restarts scenario takes it down and up again)
        self.candump = subprocess.Popen(["candump", "-L", "-d", "-D", run.channel], stdin=subprocess.DEVNULL,
                                        stdout=self._capture_file, stderr=subprocess.STDOUT)
        self.monitor = Monitor(run.channel)
        time.sleep(0.3)  # candump is C: it is reading well before this
        self.inject(MARKER_ID, b"\x5a\xa5", "marker")
        if self.monitor.wait_for(lambda f, _: f.id == MARKER_ID, 10) is None:
            raise ScenarioError(f"the monitor never saw the marker frame sent with cansend on {run.channel}")

    def inject(self, arbitration_id: int, data: bytes, label: str) -> None:
        """``cansend`` one frame; recorded so the capture can tell it from the loop's frames."""
        t = time.time()
        text = f"{arbitration_id:03X}#{data.hex().upper()}"
        result = subprocess.run(["cansend", self.run.channel, text], capture_output=True, text=True, timeout=30)
        if result.returncode != 0:
            raise ScenarioError(f"cansend {self.run.channel} {text} failed: {result.stderr.strip()}")
        self.run.injected.append(Frame(t, arbitration_id, data))
        self.run.events[f"inject_{label}"] = t

    # -- processes --------------------------------------------------------------------------------------
    def _start(self, key: str, program: str, argv: list[str]) -> Proc:
        """Start a process under ``key`` (``rig``, ``hil``, or ``rig2``... for a restart): event ``<key>_started``."""
        if key in self.procs:
            raise ScenarioError(f"a process {key!r} was already started in this scenario")
        name = program if key in ("rig", "hil") else f"{program}-{key}"
        self.procs[key] = proc = Proc(name, argv, self.run.outdir)
        self.run.events[f"{key}_started"] = proc.started
        return proc

    def start_rig(self, *extra: str, key: str = "rig") -> Proc:
        """``firmware-sim -i socketcan -c <channel> ... --json``."""
        argv = [*console_script("firmware-sim"), "-i", "socketcan", "-c", self.run.channel, "--ignore-config",
                *(a for o in OVERRIDES for a in ("--set", o)), "--stall-gap", str(RIG_STALL_GAP_S), *extra, "--json"]
        if REALTIME:
            argv[-1:-1] = ["--fifo", str(RIG_FIFO)]
        return self._start(key, "firmware-sim", argv)

    def start_hil(self, *extra: str, key: str = "hil") -> Proc:
        """``hil run -i socketcan -c <channel> --rate <RATE_HZ> ... --json`` (runs until stopped)."""
        argv = [*console_script("hil"), "run", "-i", "socketcan", "-c", self.run.channel, "--ignore-config",
                "--rate", str(RATE_HZ), *(a for o in OVERRIDES for a in ("--set", o)), "--spin-us", "0", *extra,
                "--json"]
        design = os.environ.get("PENDULUM_HIL_DESIGN")
        if design and Path(design).is_file():  # frozen on the host by tools/run_socketcan_tests
            argv[-1:-1] = ["--design", design]
        return self._start(key, "hil", argv)

    def wait(self, predicate: Callable[[Frame, Any], bool], timeout: float, what: str, *,
             proc: str | None = None, since: int = 0) -> Frame:
        """The first frame matching ``predicate``, or :class:`ScenarioError` naming ``what``."""
        assert self.monitor is not None
        p = self.procs.get(proc) if proc else None
        frame = self.monitor.wait_for(predicate, timeout, since=since, alive=p.alive if p else lambda: True)
        if frame is None:
            why = f"not within {timeout:g} s"
            if p and not p.alive():
                words = p.own_words()
                why = f"{proc} exited with {p.popen.poll()}" + (f" ({words})" if words else "")
            raise ScenarioError(f"{what}: {why}")
        return frame

    def realtime(self, key: str) -> None:
        """As root: the process's threads SCHED_FIFO, once it is up (its imports must not hog a CPU at RT)."""
        p = self.procs[key]
        if not REALTIME or not p.alive():
            return
        for tid in os.listdir(f"/proc/{p.pid}/task"):
            with contextlib.suppress(OSError):
                os.sched_setscheduler(int(tid), os.SCHED_FIFO, os.sched_param(HIL_FIFO))
        self.run.notes.append(f"{p.name}: SCHED_FIFO {HIL_FIFO}")

    def wait_balancing(self, timeout: float, *, since: int = 0, hil: str = "hil", rig: str = "rig",
                       event: str = "balancing") -> float:
        """Wait for the controller's ACTIVE heartbeat and an enabled driver (in the monitor's frames from
        index ``since``, from processes ``hil`` and ``rig``); records and returns the catch time."""
        active = self.wait(heartbeat_in("hil", NodeState.ACTIVE), timeout, f"the controller ({hil}) never balanced",
                           proc=hil, since=since)
        self.wait(lambda f, rec: isinstance(rec, DriverStatus) and rec.enabled and f.t >= active.t, 10,
                  f"the driver ({rig}) never reported Enabled=1 while the controller balanced", proc=rig, since=since)
        self.run.events[event] = active.t
        return active.t

    def set_link(self, state: str) -> tuple[float, float]:
        """``ip link set dev <channel> up|down`` (root); (time before, time after) the command."""
        before = time.time()
        result = subprocess.run(["ip", "link", "set", "dev", self.run.channel, state], capture_output=True,
                                text=True, timeout=30)
        if result.returncode != 0:
            raise ScenarioError(f"ip link set {self.run.channel} {state} failed: {result.stderr.strip()}")
        return before, time.time()

    def controller_first(self, *extra: str, up: threading.Event | None, go: threading.Event | None) -> Proc:
        """Open the bus, start ``hil run`` and wait for its first heartbeat (event ``hil_up``); set ``up``
        (also on failure), wait for ``go``, then give the controller's loop SCHED_FIFO."""
        try:
            self.open_bus()
            hil = self.start_hil(*extra)
            first = self.wait(heartbeat_in("hil"), HIL_START_TIMEOUT_S, "hil never sent a heartbeat", proc="hil")
            self.run.events["hil_up"] = first.t
        finally:
            if up is not None:
                up.set()
        if go is not None:
            go.wait()
        self.realtime("hil")
        return hil

    def kill_controller_until_the_watchdog_trips(self, hil: Proc, rig: str) -> None:
        """SIGKILL ``hil`` (event ``kill_hil``) and wait for the driver of ``rig`` to report the watchdog trip
        (event ``watchdog_tripped``)."""
        if not hil.alive():
            words = hil.own_words()
            raise ScenarioError(f"{hil.name} had exited with {hil.popen.poll()} before it was to be killed"
                                + (f" ({words})" if words else ""))
        mark = self.mark()
        self.run.events["kill_hil"] = hil.signal(signal.SIGKILL)
        hil.wait(10)
        trip = self.wait(lambda f, rec: isinstance(rec, DriverStatus) and rec.watchdog_tripped, 10,
                         "the driver never reported WatchdogTripped after the controller was killed", proc=rig,
                         since=mark)
        self.run.events["watchdog_tripped"] = trip.t

    def mark(self) -> int:
        """The monitor's frame count now: wait from here for what happens next."""
        assert self.monitor is not None
        return len(self.monitor)

    @staticmethod
    def sleep_until(t: float) -> None:
        """Sleep to wall time ``t``."""
        time.sleep(max(0.0, t - time.time()))

    def collect(self) -> None:
        """Stop whatever still runs (by PID), read the capture and the outputs; each part whatever the others do."""
        run = self.run
        for key, p in self.procs.items():
            if p.alive():
                run.notes.append(f"{p.name} was still running at the end: stopped with SIGTERM")
            cpu = p.cpu_at_signal if p.cpu_at_signal is not None else p.cpu_seconds()
            if cpu is not None:
                run.notes.append(f"{p.name}: {cpu:.1f} s CPU in {time.time() - p.started:.1f} s")
            rc = p.stop()
            run.outputs[key] = {"rc": rc, "json": p.json(), "stdout": p.stdout(), "stderr": p.stderr()}
            if key == "hil":
                run.hil_rc, run.hil_json, run.hil_stderr, run.hil_stdout = rc, p.json(), p.stderr(), p.stdout()
            elif key == "rig":
                run.rig_rc, run.rig_json, run.rig_stderr = rc, p.json(), p.stderr()
        try:
            time.sleep(0.2)  # let candump take the last frames off its socket
            if self.candump is not None:
                if self.candump.poll() is None:
                    self.candump.send_signal(signal.SIGTERM)
                    try:
                        self.candump.wait(timeout=10)
                    except subprocess.TimeoutExpired:
                        self.candump.kill()
                self.candump.wait()
                self._capture_file.close()
                run.capture, run.capture_other_lines = parse_candump_log(run.outdir / "candump.log")
        finally:
            if self.monitor is not None:
                self.monitor.close()


class ScenarioError(Exception):
    """A step of a scenario did not happen."""


@contextlib.contextmanager
def scenario(channel: str, order: str, outdir: Path) -> Iterator[tuple[Scenario, LoopRun]]:
    """Run a scenario's script; whatever happens, stop everything and record it."""
    outdir.mkdir(parents=True, exist_ok=True)
    run = LoopRun(channel=channel, order=order, outdir=outdir)
    sc = Scenario(run)
    t0 = time.time()
    try:
        yield sc, run
    except ScenarioError as err:
        run.failure = str(err)
    except Exception as err:
        run.failure = f"{type(err).__name__}: {err}"
    finally:
        sc.collect()
        run.events["scenario_seconds"] = time.time() - t0
        (outdir / "run.json").write_text(json.dumps(
            {"order": order, "channel": channel, "failure": run.failure, "events": run.events, "notes": run.notes,
             "hil_rc": run.hil_rc, "rig_rc": run.rig_rc, "hil": run.hil_json, "rig": run.rig_json,
             "outputs": {k: {"rc": o["rc"], "json": o["json"]} for k, o in run.outputs.items()},
             "injected": [(f.t, f"{f.id:03X}#{f.data.hex()}") for f in run.injected]}, indent=2, default=str))


def encoded(rec: Any) -> bytes:
    """A record's payload with a valid CRC."""
    return CODEC.encode(rec)[1]


def bad_crc(data: bytes) -> bytes:
    """The same payload with its CRC byte (the last) wrong."""
    return data[:-1] + bytes([data[-1] ^ 0xFF])


def run_rig_first(channel: str, outdir: Path, *, after: Sequence[threading.Event] = ()) -> LoopRun:
    """firmware-sim first (pendulum held upright, cart 5 cm off centre), then hil; SIGKILL hil at the end.

    Injected with cansend on the command ID while balancing: a frame of the wrong length, one with a
    bad CRC, and one frame on an ID nobody takes. After the kill and the watchdog trip: a valid
    ``Enable=0`` command (re-arms the driver), the same frame again (stale counter), a counter jump.

    ``after``: the balance window (injections, the kill) starts only once these are set, so that no other
    process's start-up runs through it (it waits at most the controller's start-up timeout for each).
    """
    with scenario(channel, "rig-first", outdir) as (sc, run):
        sc.open_bus()
        rig = sc.start_rig("--theta0", "0", "--x0", "0.05", "--hold", "always")
        sc.wait(lambda f, rec: isinstance(rec, EncoderSample), RIG_START_TIMEOUT_S,
                "firmware-sim never sent an EncoderSample", proc="rig")
        # --recover with the rig's --hold always: should the emulated VM's stalls drop the pendulum, the
        # controller safe-stops, the assistant puts it back upright and the controller catches it again,
        # so the kill below still meets an enabled driver (each fall is in hil's JSON)
        hil = sc.start_hil("--recover")
        sc.wait(heartbeat_in("hil"), HIL_START_TIMEOUT_S, "hil never sent a heartbeat", proc="hil")
        sc.realtime("hil")
        t_bal = sc.wait_balancing(30)
        if after:
            for event in after:
                event.wait(HIL_START_TIMEOUT_S)
            t_bal = max(t_bal, time.time())
            run.events["window"] = t_bal
        sc.sleep_until(t_bal + INJECT_AFTER_S)
        cmd = encoded(MotorCommand(0.0, False, 0, 0))
        sc.inject(IDS["MotorCommand"], cmd[:7], "short_command")
        time.sleep(0.1)
        sc.inject(IDS["MotorCommand"], bad_crc(encoded(MotorCommand(9.0, True, 1, 0))), "bad_crc_command")
        time.sleep(0.1)
        sc.inject(UNRELATED_ID, b"\x01\x02\x03", "unrelated")
        sc.sleep_until(max(t_bal + BALANCE_S, time.time() + AFTER_INJECTIONS_S))
        sc.kill_controller_until_the_watchdog_trips(hil, "rig")
        time.sleep(0.3)
        rearm = encoded(MotorCommand(0.0, False, 5, 0))
        mark = sc.mark()
        sc.inject(IDS["MotorCommand"], rearm, "rearm_command")
        sc.wait(lambda f, rec: isinstance(rec, DriverStatus) and not rec.watchdog_tripped, 10,
                "an Enable=0 command from cansend did not re-arm the driver", proc="rig", since=mark)
        time.sleep(0.2)
        sc.inject(IDS["MotorCommand"], rearm, "repeated_command")
        time.sleep(0.2)
        sc.inject(IDS["MotorCommand"], encoded(MotorCommand(0.0, False, 12, 0)), "jumped_command")
        time.sleep(0.5)
        run.events["stop_rig"] = rig.signal(signal.SIGTERM)
        rig.wait(30)
    return run


def run_hil_first(channel: str, outdir: Path, *, up: threading.Event | None = None,
                  go: threading.Event | None = None) -> LoopRun:
    """hil first, then firmware-sim (pendulum 0.05 rad off upright); SIGTERM the rig at the end.

    Injected with cansend while balancing: on the encoder's ID a frame of the wrong length, one with a
    bad CRC and a well-formed sample with a stale counter; on the command ID one with a bad CRC; one
    frame on an ID nobody takes. The controller must then stop by itself on stale encoder data.

    ``up`` is set once the controller is up (or the scenario failed); the rig starts only once ``go`` is
    set (the controller waits in IDLE meanwhile): so this scenario's slow start-up can overlap another
    scenario's, and nothing else runs while it balances.
    """
    with scenario(channel, "hil-first", outdir) as (sc, run):
        sc.controller_first(up=up, go=go)
        rig = sc.start_rig("--theta0", "0.05")
        t_bal = sc.wait_balancing(RIG_START_TIMEOUT_S)
        sc.sleep_until(t_bal + INJECT_AFTER_S)
        assert sc.monitor is not None
        sample = sc.monitor.latest(EncoderSample)
        sc.inject(IDS["EncoderSample"], encoded(sample)[:7], "short_sample")
        time.sleep(0.1)
        sc.inject(IDS["EncoderSample"], bad_crc(encoded(sample)), "bad_crc_sample")
        time.sleep(0.1)
        sc.inject(IDS["EncoderSample"], encoded(sc.monitor.latest(EncoderSample)), "stale_sample")  # a duplicate
        time.sleep(0.1)
        sc.inject(IDS["MotorCommand"], bad_crc(encoded(MotorCommand(-9.0, True, 3, 0))), "bad_crc_command")
        time.sleep(0.1)
        sc.inject(UNRELATED_ID, b"\x01\x02\x03", "unrelated")
        sc.sleep_until(max(t_bal + BALANCE_S, time.time() + AFTER_INJECTIONS_S))
        run.events["stop_rig"] = rig.signal(signal.SIGTERM)
        rig.wait(30)
        hil = sc.procs["hil"]
        if hil.wait(30) is None:
            raise ScenarioError("hil did not stop within 30 s of the rig going silent")
        run.events["hil_exited"] = hil.ended or time.time()
    return run


def run_restarts(channel: str, outdir: Path, *, up: threading.Event | None = None,
                 go: threading.Event | None = None) -> LoopRun:
    """Each process restarted in turn while the other stays up (``hil run --recover``, ``firmware-sim --hold
    always``, the pendulum upright and the cart 5 cm off centre).

    The controller starts first and waits in IDLE (``up`` / ``go`` as in :func:`run_hil_first`); the rig
    starts, the controller catches and balances. The rig is stopped (SIGTERM): the controller safe-stops on
    stale data and stays up. A new rig process starts (``rig2``; its assistant holds the pendulum until the
    driver is enabled): the controller re-arms on the fresh data and catches again. The controller is
    killed (SIGKILL): the rig's watchdog trips and the assistant holds the pendulum. A new controller starts
    (``hil2``): it re-arms the driver with its first commands, catches and balances. Then the interface
    goes down (``ip link set down``, as root; else SIGTERM stops the controller): the controller cannot
    send, stops and exits 1; the rig's watchdog trips. The interface comes back up; the rig is stopped.
    """
    with scenario(channel, "restarts", outdir) as (sc, run):
        hil = sc.controller_first("--recover", up=up, go=go)
        held = ("--theta0", "0", "--x0", "0.05", "--hold", "always")
        rig = sc.start_rig(*held)
        t_bal = sc.wait_balancing(RIG_START_TIMEOUT_S)
        sc.sleep_until(t_bal + RESTART_BALANCE_S)
        # the rig goes away and comes back
        mark = sc.mark()
        run.events["stop_rig"] = rig.signal(signal.SIGTERM)
        rig.wait(30)
        stopped = sc.wait(heartbeat_in("hil", NodeState.FAULT), 10,
                          "the controller did not stop when the rig went silent", proc="hil", since=mark)
        run.events["hil_fault"] = stopped.t
        time.sleep(2 * STALE_TIME_S)
        mark = sc.mark()
        rig2 = sc.start_rig(*held, key="rig2")
        sc.wait_balancing(RIG_START_TIMEOUT_S, since=mark, rig="rig2", event="balancing_again")
        sc.sleep_until(run.events["balancing_again"] + RESTART_BALANCE_S)
        # the controller dies and a new one takes over
        sc.kill_controller_until_the_watchdog_trips(hil, "rig2")
        mark = sc.mark()
        sc.start_hil(key="hil2")
        first = sc.wait(heartbeat_in("hil"), HIL_START_TIMEOUT_S, "the new hil never sent a heartbeat", proc="hil2",
                        since=mark)
        run.events["hil2_up"] = first.t
        sc.realtime("hil2")
        sc.wait_balancing(30, since=mark, hil="hil2", rig="rig2", event="balancing_third")
        sc.sleep_until(run.events["balancing_third"] + RESTART_BALANCE_S)
        hil2 = sc.procs["hil2"]
        if os.geteuid() != 0:
            run.notes.append("not root: the interface was not taken down; SIGTERM stopped the new controller")
            run.events["stop_hil2"] = hil2.signal(signal.SIGTERM)
        else:
            # link_down: when the interface was certainly down; link_up: the latest it was still down
            run.events["stop_hil2"], run.events["link_down"] = sc.set_link("down")
        if hil2.wait(30) is None:
            raise ScenarioError("the new hil did not stop within 30 s")
        run.events["hil2_exited"] = hil2.ended or time.time()
        if "link_down" in run.events:
            time.sleep(max(0.0, run.events["link_down"] + 3 * WATCHDOG_S - time.time()))  # the rig trips meanwhile
            mark = sc.mark()
            run.events["link_up"], _ = sc.set_link("up")
            sc.wait(lambda f, rec: isinstance(rec, DriverStatus), 10,
                    "the rig did not send again once the interface was back up", proc="rig2", since=mark)
        time.sleep(0.5)
        run.events["stop_rig2"] = rig2.signal(signal.SIGTERM)
        rig2.wait(30)
    return run


def pendulum_angle(rec: EncoderSample) -> float:
    """The pendulum's angle from upright [rad], in [-pi, pi), of a sample (the rig's calibration)."""
    return calibrate(SUITE_PARAMS.encoders, rec)[0]


def swinging(monitor: Monitor) -> Callable[[Frame, Any], bool]:
    """Predicate: the driver reports itself enabled and driven (|applied| > SWING_VOLTS_V) while the last
    sample has the pendulum far from upright (more than SWING_FAR_RAD): what a bus observer sees of a swing."""

    def seen(f: Frame, rec: Any) -> bool:
        if not (isinstance(rec, DriverStatus) and rec.enabled and abs(rec.applied_voltage) > SWING_VOLTS_V):
            return False
        sample = monitor.latest(EncoderSample)
        return sample is not None and abs(pendulum_angle(sample)) > SWING_FAR_RAD

    return seen


def run_swing_up(channel: str, outdir: Path, *, up: threading.Event | None = None,
                 go: threading.Event | None = None) -> LoopRun:
    """Swing-up from hanging over the bus (issue 10): ``firmware-sim --start hanging`` and ``hil run --swing-up``.

    The controller starts first and waits in IDLE (``up`` / ``go`` as in :func:`run_hil_first`); the rig
    starts hanging and the controller swings it. Mid-swing (SWING_AFTER_S after the driver first reports
    itself driven with the pendulum far from upright) the controller gets SIGINT (event ``sigint``): it must
    send 0 V and Enable=0 and exit 0. The rig stays up, the pendulum swinging freely; a new controller
    (``hil2``, ``--swing-up``) starts, swings it up and balances: event ``balanced`` once the samples have
    kept the pendulum within UPRIGHT_RAD of upright for UPRIGHT_HOLD_S with the driver enabled. Then the
    new controller and the rig are stopped (SIGTERM, by PID).
    """
    with scenario(channel, "swing-up", outdir) as (sc, run):
        hil = sc.controller_first("--swing-up", up=up, go=go)
        assert sc.monitor is not None
        monitor = sc.monitor
        mark = sc.mark()
        rig = sc.start_rig("--start", "hanging")
        sc.wait(lambda f, rec: isinstance(rec, EncoderSample), RIG_START_TIMEOUT_S,
                "firmware-sim never sent an EncoderSample", proc="rig", since=mark)
        first = sc.wait(swinging(monitor), 60, "the controller never drove the hanging pendulum (a swing)",
                        proc="hil", since=mark)
        run.events["swinging"] = first.t
        sc.sleep_until(first.t + SWING_AFTER_S)
        if not hil.alive():
            raise ScenarioError(f"hil exited with {hil.popen.poll()} mid-swing ({hil.own_words()})")
        run.events["sigint"] = hil.signal(signal.SIGINT)
        if hil.wait(30) is None:
            raise ScenarioError("hil did not exit within 30 s of SIGINT")
        run.events["hil_exited"] = hil.ended or time.time()
        mark = sc.mark()
        hil2 = sc.start_hil("--swing-up", key="hil2")
        up2 = sc.wait(heartbeat_in("hil"), HIL_START_TIMEOUT_S, "the new hil never sent a heartbeat", proc="hil2",
                      since=mark)
        run.events["hil2_up"] = up2.t
        sc.realtime("hil2")
        held_since: float | None = None
        deadline = time.monotonic() + SWING_UP_TIMEOUT_S
        index = sc.mark()
        while held_since is None or time.time() - held_since < UPRIGHT_HOLD_S:
            if time.monotonic() > deadline or not hil2.alive() or not rig.alive():
                words = hil2.own_words() if not hil2.alive() else ""
                raise ScenarioError(f"the new controller did not swing the pendulum up and balance it within "
                                    f"{SWING_UP_TIMEOUT_S:g} s" + (f" (hil2 exited: {words})" if words else ""))
            for f, rec in monitor.snapshot(index):
                index += 1
                if isinstance(rec, EncoderSample):
                    status = monitor.latest(DriverStatus)
                    near = abs(pendulum_angle(rec)) < UPRIGHT_RAD and status is not None and status.enabled
                    held_since = (held_since or f.t) if near else None
            time.sleep(0.05)
        run.events["balanced"] = held_since
        run.events["stop_hil2"] = hil2.signal(signal.SIGTERM)
        hil2.wait(30)
        run.events["stop_rig"] = rig.signal(signal.SIGTERM)
        rig.wait(30)
    return run


def stop_command_after(run: LoopRun, t: float, cmds: Sequence[Frame] | None = None) -> Frame | None:
    """The first MotorCommand with 0 V and Enable=0 on the bus after wall time ``t``."""
    for f in cmds if cmds is not None else run.frames_of("MotorCommand"):
        if f.t > t:
            rec = f.record()
            if rec.voltage == 0.0 and not rec.enable:
                return f
    return None


def first_driven_command(run: LoopRun, t: float) -> Frame | None:
    """The first MotorCommand with Enable=1 after wall time ``t``."""
    return next((f for f in run.frames_of("MotorCommand") if f.t > t and f.record().enable), None)


def swing_up_summary(run: LoopRun, cmds: Sequence[Frame]) -> list[str]:
    """The swing-up scenario's figures: SIGINT to the 0 V frame, the new controller's swing to balance."""
    ev, parts = run.events, []
    if "sigint" in ev:
        off = stop_command_after(run, ev["sigint"], cmds)
        if off is not None:
            parts.append(f"SIGINT mid-swing to a 0 V, Enable=0 frame {1e3 * (off.t - ev['sigint']):.0f} ms")
    if "hil2_started" in ev and ev.get("balanced"):
        driven = first_driven_command(run, ev["hil2_started"])
        if driven is not None:
            parts.append(f"new controller swung up in {ev['balanced'] - driven.t:.1f} s (first driven command to "
                         f"{UPRIGHT_HOLD_S:g} s within {math.degrees(UPRIGHT_RAD):.0f} deg of upright)")
        parts.append(f"new controller started to balanced {ev['balanced'] - ev['hil2_started']:.1f} s")
    if "scenario_seconds" in ev:
        parts.append(f"scenario {ev['scenario_seconds']:.0f} s")
    return parts


def timing_summary(run: LoopRun) -> str:
    """One line of what a scenario measured: start-up times, balance, stop latencies, gaps."""
    parts = [f"FAILED ({run.failure})"] if run.failure else []
    ev = run.events
    loop = run.loop_frames

    def first_t(ids: frozenset[int]) -> float | None:
        return next((f.t for f in loop if f.id in ids), None)

    for name, ids, key in (("hil", HIL_IDS, "hil_started"), ("firmware-sim", RIG_IDS, "rig_started")):
        t = first_t(ids)
        if t is not None and key in ev:
            parts.append(f"{name} start-up {t - ev[key]:.1f} s")
    hb = [(f.t, f.record().state) for f in loop if f.id == IDS["HeartbeatHil"]]
    active = [t for t, s in hb if s == NodeState.ACTIVE]
    if active and run.order not in ("restarts", "swing-up"):  # there: told apart by the lines below
        parts.append(f"balanced {active[-1] - active[0]:.1f} s")
    cmds = [f for f in loop if f.id == IDS["MotorCommand"]]
    if "watchdog_tripped" in ev and cmds:
        last = max(f.t for f in cmds if f.t <= ev.get("kill_hil", float("inf")) + 1)
        parts.append(f"watchdog trip {1e3 * (ev['watchdog_tripped'] - last):.0f} ms after the last command")
    rig_t = [f.t for f in loop if f.id in RIG_IDS]
    if run.order == "hil-first" and rig_t and cmds:
        off = next((f.t for f in cmds if f.t > rig_t[-1] and not f.record().enable), None)
        if off is not None:
            parts.append(f"controller stopped {1e3 * (off - rig_t[-1]):.0f} ms after the rig went silent")
    if run.order == "restarts":
        for label, started, caught in (("new rig", "rig2_started", "balancing_again"),
                                       ("new controller", "hil2_started", "balancing_third")):
            if started in ev and caught in ev:
                parts.append(f"{label} started to caught {ev[caught] - ev[started]:.1f} s")
        if "link_down" in ev and "hil2_exited" in ev:
            parts.append(f"interface down: the controller exited {ev['hil2_exited'] - ev['link_down']:.2f} s later")
    if run.order == "swing-up":
        parts += swing_up_summary(run, cmds)
    samples = [f.t for f in loop if f.id == IDS["EncoderSample"]]
    if len(samples) > 1 and run.order != "restarts":  # there the rig is away for seconds on purpose
        gaps = [b - a for a, b in itertools.pairwise(samples)]
        parts.append(f"sample gap max {1e3 * max(gaps):.0f} ms (nominal {1e3 / RATE_HZ:.0f})")
    if run.rig_json:
        st = run.rig_json.get("host_stalls", {})
        parts.append(f"rig stalls {st.get('count')} (max {1e3 * st.get('max_s', 0):.0f} ms)")
    if run.hil_json:
        parts.append(f"hil deadline misses {run.hil_json.get('deadline_misses')}/{run.hil_json.get('cycles')}")
    return "; ".join(parts)


def completed(run: LoopRun) -> LoopRun:
    """The run, or a failure saying which step of the scenario did not happen."""
    if run.failure:
        pytest.fail(f"scenario step failed: {run.failure}\n{run.describe()}", pytrace=False)
    return run
