"""One ``hil bench`` case: the real controller loop against the rig, with its loads and cyclictest beside it.

A case is a plain dict (see :func:`default_case`); :func:`run_case` runs it in this process and returns
its measured figures (:func:`hil.suites.bench.report.case_figures`). ``hil bench`` runs every case in a fresh
child process (``python -m hil.suites.bench.case CASE_JSON``), so process-wide settings (gc, scheduler, the
OpenBLAS variable) never leak from one case into the next, and two-process cases run inside a private
network namespace.

- ``inproc``: rig (:func:`firmware_sim.rig.run_realtime`, a thread) and controller on python-can's
  ``virtual`` bus, as ``hil sim`` runs in real time.
- ``twoproc``: the rig is ``firmware-sim`` in its own process on ``-i/-c`` (default: udp_multicast on
  239.74.163.2, only inside a private network namespace that holds nothing but ``lo``).

The controller is :class:`hil.node.control_node.ControlNode` on :func:`hil.timing.run_fixed_rate`; its deadlines
are phase-locked to the encoder frames (``lead_us`` after their arrival) so that it uses each sample
right after it arrives, as a sensor-synchronised rig would.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Callable
from typing import Any

from hil.timing import Tuning, phase_lock

DEFAULT_CHANNEL = "239.74.163.2"


def default_case() -> dict[str, Any]:
    """A case with every field at its default: 1 kHz, 10 s, in-process, idle, no tuning."""
    return {
        "setup": "inproc", "scenario": "idle", "rate": 1000.0, "duration": 10.0, "cycles": None,
        "bus_load_pct": 50.0, "bitrate": 1e6, "lead_us": 100.0, "stall_gap": 0.010,
        "tuning": Tuning().as_dict(),
        "openblas1": False, "cyclictest": True, "interface": None, "channel": None, "params": "default",
        "overrides": [], "theta0": 0.05, "slow_every": 0, "slow_periods": 0.0, "label": "",
    }


def _isolated_netns() -> tuple[bool, list[str]]:
    """(whether this network namespace has no interface but ``lo``, the interfaces seen).

    Read from ``/proc/self/net/dev`` (the caller's own namespace; ``/sys/class/net`` shows the one
    sysfs was mounted in).
    """
    try:
        with open("/proc/self/net/dev") as fh:
            names = sorted(line.split(":")[0].strip() for line in fh.readlines()[2:] if ":" in line)
    except OSError:
        return False, []
    return names == ["lo"], names


def setup_netns_loopback() -> None:
    """Inside a fresh private namespace: ``lo`` up, multicast on, 224.0.0.0/4 routed to it."""
    ok, names = _isolated_netns()
    if not ok:
        raise RuntimeError(f"refusing udp_multicast: this network namespace has interfaces {names}, "
                           "not just lo (run in 'unshare -n')")
    for cmd in (["ip", "link", "set", "lo", "up"], ["ip", "link", "set", "lo", "multicast", "on"],
                ["ip", "route", "replace", "224.0.0.0/4", "dev", "lo"]):
        subprocess.run(cmd, check=True, capture_output=True)


def _make_parts(case: dict[str, Any]) -> tuple[Any, Any]:
    from hil import params as params_mod
    from hil.control.design import make_design

    p = params_mod.load(case["params"], [*case["overrides"], f"encoders.rate={case['rate']}"])
    return p, make_design(p, kind="voltage", rate=case["rate"])


def _other_cpus(loop_cpus: tuple[int, ...] | None) -> list[int]:
    allowed = sorted(os.sched_getaffinity(0))
    busy = set(loop_cpus) if loop_cpus else {allowed[-1]}
    return [c for c in allowed if c not in busy]


def run_case(case: dict[str, Any]) -> dict[str, Any]:
    """Run one case in this process (two-process: this process is the controller); its figures."""
    from hil.suites.bench.load import (
        bus_load_thread,
        parse_cyclictest,
        start_cpu_load,
        start_cyclictest,
        stop_cpu_load,
        stop_cyclictest,
    )
    from hil.suites.bench.report import case_figures

    c = {**default_case(), **case}
    tuning = Tuning.from_dict(c["tuning"])
    period = 1.0 / c["rate"]
    duration = c["cycles"] * period if c["cycles"] else c["duration"]
    notes: list[str] = []
    tmp = tempfile.mkdtemp(prefix="hil-bench-")
    cpu_load = None
    if "cpu" in c["scenario"]:
        cpu_load = start_cpu_load(_other_cpus(tuning.cpus))
        if cpu_load.get("note"):
            notes.append(cpu_load["note"])
    cyc = None
    cyc_path = os.path.join(tmp, "cyclictest.txt")
    loop_cpu = tuning.cpus[0] if tuning.cpus else None
    try:
        runner = _run_inproc if c["setup"] == "inproc" else _run_twoproc
        raw = runner(c, tuning, period, duration, notes,
                     lambda: start_cyclictest(period, duration + 1.0, cpu=loop_cpu, priority=tuning.fifo_priority,
                                              out_path=cyc_path) if c["cyclictest"] else None,
                     bus_load_thread)
        cyc = raw.pop("cyclictest_proc", None)
    finally:
        if cpu_load is not None:
            stop_cpu_load(cpu_load)
    cyc_lat = None
    if cyc is not None:
        stop_cyclictest(cyc, timeout=3.0)
        with open(cyc_path) as fh:
            cyc_lat = parse_cyclictest(fh.read())
    elif c["cyclictest"]:
        notes.append("cyclictest not installed (apt-get install rt-tests): no OS floor, no ratio")
    return case_figures(c, raw, cyc_lat, period, notes)


def _run_inproc(c: dict[str, Any], tuning: Any, period: float, duration: float, notes: list[str],
                start_cyc: Callable[[], Any], bus_load_thread: Callable[..., Any]) -> dict[str, Any]:
    from firmware_sim.rig import Rig
    from hil.app.sim import rig_in_thread
    from hil.control.controller import Controller, Supervision
    from hil.node.control_node import ControlNode
    from hil.node.rig_io import RigInterface
    from hil.protocol import controller_ids, default_codec, rig_ids
    from hil.timing import run_fixed_rate, tuned
    from hil.transport import BusOptions, open_frame_io
    from hil.transport.records import FrameRecorder

    p, design = _make_parts(c)
    codec = default_codec()
    bus = BusOptions.virtual(f"hil-bench-{uuid.uuid4().hex[:12]}")
    with tuned(tuning):
        clock = tuning.clock()
        ctl_rec, rig_rec = FrameRecorder(), FrameRecorder()
        ctl_io = open_frame_io(bus, clock.now, accept=controller_ids(codec), keep_backend_time=True,
                               arrival_id=codec.frame_id("EncoderSample"), listener=ctl_rec)
        ctl_rec.backend = ctl_io
        rig_io = open_frame_io(bus, clock.now, accept=rig_ids(codec), listener=rig_rec)
        load_io = open_frame_io(bus, clock.now) if "bus" in c["scenario"] else None
        rig = Rig(p, rig_io, codec=codec, theta0=c["theta0"], t0=clock.now())
        node = ControlNode(RigInterface(ctl_io, codec, p.encoders), Controller(design, Supervision.from_params(p)))
        load = None
        try:
            with rig_in_thread(rig, clock, node):
                load = bus_load_thread(load_io, c["bus_load_pct"], bitrate=c["bitrate"]) if load_io else None
                _wait_for(lambda: ctl_io.last_arrival is not None, 2.0,
                          lambda: node.rig.read(clock.now()))
                cyc = start_cyc()
                timing = _control_loop(c, clock, node, period, duration, ctl_io, run_fixed_rate)
        finally:
            if load is not None:
                load[1].set()
                load[0].join(timeout=2.0)
            for io in (ctl_io, rig_io, load_io):
                if io is not None:
                    io.shutdown()
    return {"timing": timing, "telemetry": node.telemetry.array(), "ctl": ctl_rec.records(),
            "rig": rig_rec.records(), "rig_stalls": list(rig.stalls), "cyclictest_proc": cyc,
            "bus_load": load[2] if load else None, "controller_rx": dict(node.rig.rx),
            "final_mode": node.ctl.mode.name.lower(), "reason": node.ctl.reason}


def _wait_for(done: Callable[[], bool], timeout: float, poll: Callable[[], Any]) -> bool:
    """Call ``poll`` every ms until ``done()`` or ``timeout`` [s]; whether it got done."""
    end = time.perf_counter() + timeout
    while time.perf_counter() < end:
        poll()
        if done():
            return True
        time.sleep(0.001)
    return False


def _control_loop(c: dict[str, Any], clock: Any, node: Any, period: float, duration: float, ctl_io: Any,
                  run_fixed_rate: Callable[..., Any]) -> Any:
    """The controller's loop as ``hil run`` has it, phase-locked; optionally slowed on purpose (tests)."""
    slow_every, slow = int(c["slow_every"]), float(c["slow_periods"]) * period

    def cycle(k: int, t: float) -> bool:
        node.cycle(clock.now(), period)
        if slow_every and k % slow_every == slow_every - 1:
            time.sleep(slow)
        return True

    lock = phase_lock(lambda: ctl_io.last_arrival, period, c["lead_us"] * 1e-6)
    n = math.ceil(duration / period)
    return run_fixed_rate(clock, period, cycle, cycles=n, t0=clock.now() + 0.01, phase=lock,
                          prealloc=bool(c["tuning"].get("prealloc")))


def _run_twoproc(c: dict[str, Any], tuning: Any, period: float, duration: float, notes: list[str],
                 start_cyc: Callable[[], Any], bus_load_thread: Callable[..., Any]) -> dict[str, Any]:
    from hil.control.controller import Controller, Supervision
    from hil.node.control_node import ControlNode
    from hil.node.rig_io import RigInterface
    from hil.protocol import controller_ids, default_codec
    from hil.timing import run_fixed_rate, tuned
    from hil.transport import BusOptions, open_frame_io
    from hil.transport.records import FrameRecorder, load_records

    interface = c["interface"] or "udp_multicast"
    channel = c["channel"] or DEFAULT_CHANNEL
    if interface == "udp_multicast":
        setup_netns_loopback()
    p, design = _make_parts(c)
    codec = default_codec()
    tmp = tempfile.mkdtemp(prefix="hil-bench-rig-")
    rig_log = os.path.join(tmp, "rig-frames.csv")
    bus_args = ["-i", interface, "-c", channel, "--ignore-config"]
    overrides = [a for o in [*c["overrides"], f"encoders.rate={c['rate']}"] for a in ("--set", o)]
    rig_cmd = [sys.executable, "-m", "firmware_sim.cli", *bus_args, "--params", c["params"], *overrides,
               "--theta0", str(c["theta0"]), "--duration", str(duration + 8.0), "--frame-log", rig_log, "--json",
               *tuning.thread_argv()]
    rig_proc = subprocess.Popen(rig_cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    load_proc = None
    if "bus" in c["scenario"]:
        load_proc = subprocess.Popen([sys.executable, "-m", "hil.suites.bench.load", *bus_args, "--percent",
                                      str(c["bus_load_pct"]), "--line-bitrate", str(c["bitrate"])],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    cyc = None
    ctl_rec = FrameRecorder()
    ctl_io = None
    rig_out: dict[str, Any] = {}
    try:
        with tuned(tuning):
            clock = tuning.clock()
            ctl_io = open_frame_io(BusOptions(interface=interface, channel=channel, ignore_config=True), clock.now,
                                   accept=controller_ids(codec), keep_backend_time=True,
                                   arrival_id=codec.frame_id("EncoderSample"), listener=ctl_rec)
            ctl_rec.backend = ctl_io
            node = ControlNode(RigInterface(ctl_io, codec, p.encoders),
                               Controller(design, Supervision.from_params(p)))
            started = _wait_for(lambda: ctl_io.last_arrival is not None, 20.0,
                                lambda: node.rig.read(clock.now()))
            if not started:
                raise RuntimeError("the rig process sent no encoder frame within 20 s")
            time.sleep(0.2)  # let the rig settle into its loop
            node.rig.read(clock.now())
            cyc = start_cyc()
            try:
                timing = _control_loop(c, clock, node, period, duration, ctl_io, run_fixed_rate)
            finally:
                node.safe_stop(clock.now(), "end of run")
    finally:
        for proc in (load_proc, rig_proc):
            if proc is not None and proc.poll() is None:
                proc.terminate()
        for proc in (load_proc, rig_proc):
            if proc is not None:
                try:
                    out, err = proc.communicate(timeout=10)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    out, err = proc.communicate()
                if proc is rig_proc:
                    try:
                        rig_out = json.loads(out)
                    except ValueError:
                        notes.append(f"firmware-sim output unreadable: {err.strip()[-300:]}")
        if ctl_io is not None:
            ctl_io.shutdown()
    rig_records = load_records(rig_log) if os.path.exists(rig_log) else []
    return {"timing": timing, "telemetry": node.telemetry.array(), "ctl": ctl_rec.records(), "rig": rig_records,
            "rig_stalls": [], "rig_summary": rig_out, "cyclictest_proc": cyc, "controller_rx": dict(node.rig.rx),
            "final_mode": node.ctl.mode.name.lower(), "reason": node.ctl.reason,
            "echo_dropped": ctl_io.stats["rx_own_echo"]}


def main(argv: list[str] | None = None) -> int:
    """``python -m hil.suites.bench.case CASE_JSON``: run one case, print its figures as one JSON line."""
    from hil.cli.signals import interrupted_by, stop_signals

    argv = sys.argv[1:] if argv is None else argv
    case = json.loads(argv[0])
    try:
        with stop_signals():  # SIGTERM from hil bench: the finally blocks end the loads, cyclictest, the rig
            result = run_case(case)
    except KeyboardInterrupt as err:
        print(json.dumps({"error": f"interrupted by {interrupted_by(err)}", "interrupted": True}))
        return 0
    except Exception as err:  # reported to the parent, which prints it
        from hil.timing import TuningError

        kind = "tuning" if isinstance(err, TuningError) else type(err).__name__
        print(json.dumps({"error": f"{kind}: {err}"}))
        return 2
    print(json.dumps(result, default=float))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
