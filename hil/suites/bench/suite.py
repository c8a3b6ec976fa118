"""The latency/jitter suite: its cases, each run in a fresh child process, and the rate sweep's verdict.

Each case (setup × scenario × tuning × rate) runs in a fresh child process (:mod:`hil.suites.bench.case`) with
cyclictest beside it at the same interval; the figures are made by :mod:`hil.suites.bench.report` from
:mod:`hil.suites.bench.stats`. ``hil bench`` (:mod:`hil.cli.bench`) builds the cases from its options.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext
from typing import Any

from hil.suites.bench.stats import check_thresholds
from hil.timing import BEST_TUNING, Tuning

SCENARIOS = ("idle", "cpu", "bus", "cpu+bus")
SETUPS = ("inproc", "twoproc")

# The default is hil run's (hil.timing.BEST_TUNING, docs/timing.md); --no-tuning starts from every option off.
DEFAULT_TUNING: dict[str, Any] = BEST_TUNING.as_dict()
NO_TUNING: dict[str, Any] = Tuning().as_dict()


def tuning_variants(best: dict[str, Any], *, fifo: int = 80, cpu: int | None = None) -> list[tuple[dict, bool]]:
    """(tuning, openblas1) pairs that measure each option on and off: none, each alone, all, all but each."""
    cpu = cpu if cpu is not None else max(os.sched_getaffinity(0))
    full = {**best, "spin": best["spin"] or 200e-6, "timer_slack_ns": best["timer_slack_ns"] or 1,
            "fifo_priority": best["fifo_priority"] or fifo, "cpus": best["cpus"] or [cpu], "gc_freeze": True,
            "prealloc": True}
    out: list[tuple[dict, bool]] = [(dict(NO_TUNING), False)]
    for key in ("spin", "timer_slack_ns", "fifo_priority", "cpus", "gc_freeze", "prealloc"):
        out.append(({**NO_TUNING, key: full[key]}, False))
    out.append((dict(NO_TUNING), True))
    out.append((dict(full), True))
    for key in ("spin", "timer_slack_ns", "fifo_priority", "cpus", "gc_freeze", "prealloc"):
        out.append(({**full, key: NO_TUNING[key]}, True))
    out.append((dict(full), False))
    return out


def _case_command(case: dict[str, Any]) -> list[str]:
    cmd = [sys.executable, "-m", "hil.suites.bench.case", json.dumps(case)]
    if case["setup"] == "twoproc" and (case["interface"] or "udp_multicast") == "udp_multicast":
        from hil.suites.bench.case import _isolated_netns

        if not _isolated_netns()[0]:
            unshare = shutil.which("unshare")
            if unshare is None or os.geteuid() != 0:
                raise PermissionError("twoproc on udp_multicast needs a private network namespace: run as root "
                                      "(unshare -n), or give a bus with -i/-c (e.g. socketcan vcan0)")
            cmd = [unshare, "-n", "--", *cmd]
    return cmd


def case_seconds(case: dict[str, Any]) -> float:
    """How long the case's loop runs [s]."""
    return case["cycles"] / case["rate"] if case["cycles"] else case["duration"]


def _signal_group(proc: subprocess.Popen, sig: int) -> None:
    """``sig`` to the process group ``proc`` leads; to ``proc`` alone before it has made its group (setsid)."""
    try:
        os.killpg(proc.pid, sig)
    except ProcessLookupError:
        try:
            proc.send_signal(sig)
        except ProcessLookupError:
            pass


def end_process_group(proc: subprocess.Popen, grace: float = 10.0) -> None:
    """End ``proc`` and everything in its process group: SIGTERM by the group's PID, again every 0.5 s until
    ``proc`` has ended (a signal that reaches a child between fork and exec is lost), SIGKILL after ``grace``
    [s]; then wait for the rest of the group (up to 5 s, then SIGKILL)."""
    end = time.monotonic() + grace
    while proc.poll() is None and time.monotonic() < end:
        _signal_group(proc, signal.SIGTERM)
        try:
            proc.communicate(timeout=0.5)
        except subprocess.TimeoutExpired:
            pass
    if proc.poll() is None:
        _signal_group(proc, signal.SIGKILL)
        proc.communicate()
    for _ in range(100):  # what the leader started may still be ending
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.05)
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass


def run_case_child(case: dict[str, Any], timeout_pad: float = 60.0,
                   hold: Callable[[], AbstractContextManager[Any]] = nullcontext) -> dict[str, Any]:
    """Run one case in a fresh child process; its figures, or ``{"error": ...}``. ``hold()``: a context in which
    stop signals wait (:meth:`hil.cli.signals.StopFlag.held`), around the start of the child."""
    env = dict(os.environ)
    if case["openblas1"]:
        env["OPENBLAS_NUM_THREADS"] = "1"
    else:
        env.pop("OPENBLAS_NUM_THREADS", None)
    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env["PYTHONPATH"] = repo + os.pathsep + env.get("PYTHONPATH", "")
    duration = case_seconds(case)
    try:
        cmd = _case_command(case)
    except PermissionError as err:
        return {"label": case["label"], "rate_hz": case["rate"], "error": str(err), "usage": True}
    # its own process group (the case's children: cyclictest, CPU burners, firmware-sim, the load sender), so
    # that an interrupted or hung case is ended with everything it started, by the group's PID; a stop signal
    # waits (``hold``) until the child exists, so that its PID is known
    proc = None
    try:
        with hold():
            proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                                    start_new_session=True)
        stdout, stderr = proc.communicate(timeout=duration + timeout_pad)
    except subprocess.TimeoutExpired:
        end_process_group(proc)
        return {"label": case["label"], "rate_hz": case["rate"], "error": "case timed out"}
    except BaseException:  # SIGINT/SIGTERM to hil bench: end the case and all it started, then go on up
        if proc is not None:
            end_process_group(proc)
        raise
    lines = [ln for ln in stdout.splitlines() if ln.startswith("{")]
    if not lines:
        return {"label": case["label"], "rate_hz": case["rate"],
                "error": f"no result (exit {proc.returncode}): {stderr.strip()[-500:]}"}
    out = json.loads(lines[-1])
    out.setdefault("label", case["label"])
    out.setdefault("rate_hz", case["rate"])
    if "error" in out and out["error"].startswith("tuning:"):
        out["usage"] = True
    return out


def sweep_summary(results: list[dict[str, Any]], thresholds: dict[str, float | None], *,
                  bitrate: float = 1e6) -> dict[str, Any]:
    """Per rate: whether every case holds ``thresholds``, the bus load the rate needs; the highest rate that holds."""
    from hil.protocol import default_codec
    from hil.suites.bench.load import background_bits_per_s, bus_load_for_rate, max_rate_for_bus

    bg = background_bits_per_s(default_codec())
    rows = []
    for rate in sorted({r["rate_hz"] for r in results if "rate_hz" in r}):
        at = [r for r in results if r.get("rate_hz") == rate]
        # a case that did not run does not hold: it fails with its error
        fails = [f for r in at for f in ([f"case failed: {r['error']}"] if "error" in r else
                                         check_thresholds(r, **thresholds))]
        rows.append({"rate_hz": rate, "holds": not fails, "fails": fails,
                     "bus_load_needed": bus_load_for_rate(rate, bitrate=bitrate, background_bits_per_s=bg)})
    holding = [r["rate_hz"] for r in rows if r["holds"]]
    return {"rates": rows, "highest_sustainable_hz": max(holding) if holding else None,
            "thresholds": thresholds,
            "bus_limit_hz": max_rate_for_bus(bitrate=bitrate, background_bits_per_s=bg),
            "bus_limit_hz_two_frames_only": max_rate_for_bus(bitrate=bitrate)}
