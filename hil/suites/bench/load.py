"""What ``hil bench`` runs beside the loop: CPU load, bus load, and cyclictest (the OS floor).

- CPU load: ``stress-ng --cpu`` pinned to the other cores where installed, else busy-looping worker
  processes of our own (also pinned). Started and stopped by PID.
- Bus load: a sender of 8-byte frames on two foreign IDs, one of higher priority than every frame of
  ours (0x050) and one of lower (0x500), at a chosen share of the bitrate (exact stuffed frame lengths).
  In a thread (in-process) or as ``python -m hil.suites.bench.load`` (two-process).
- cyclictest (Debian ``rt-tests``) at the loop's interval, every sample kept (``-v``).
- Bus arithmetic: the exact bit length of a classic CAN frame, with stuffing, and the load a loop rate needs.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import random
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from firmware_sim.bus_timing import frame_bits

LOAD_IDS = (0x050, 0x500)  # above (lower ID wins arbitration) and below every ID of ours


# -- CAN frame arithmetic -----------------------------------------------------------------------------

def worst_frame_bits(dlc: int = 8) -> int:
    """Worst-case bits of a classic 11-bit frame with ``dlc`` bytes (Davis et al.): 135 for 8 bytes."""
    return frame_bits(0, bytes(dlc), worst_case=True)


def bus_load_for_rate(rate: float, *, bitrate: float = 1e6, frames_per_cycle: int = 2,
                      background_bits_per_s: float = 0.0) -> float:
    """Share of ``bitrate`` [bit/s] a loop at ``rate`` [Hz] needs with ``frames_per_cycle`` worst-case frames."""
    return (rate * frames_per_cycle * worst_frame_bits(8) + background_bits_per_s) / bitrate


def max_rate_for_bus(*, bitrate: float = 1e6, frames_per_cycle: int = 2, background_bits_per_s: float = 0.0,
                     max_load: float = 1.0) -> float:
    """Highest loop rate [Hz] the bus carries at ``max_load`` (1.0: the wire is full)."""
    return (max_load * bitrate - background_bits_per_s) / (frames_per_cycle * worst_frame_bits(8))


def background_bits_per_s(codec: Any) -> float:
    """Worst-case bits/s of the protocol's periodic frames other than the per-cycle pair."""
    total = 0.0
    for name in ("DriverStatus", "HeartbeatHil", "HeartbeatEncoder", "HeartbeatDriver"):
        period = codec.period(name)
        if period > 0:
            dlc = codec.db.get_message_by_name(name).length
            total += worst_frame_bits(dlc) / period
    return total


# -- bus load ----------------------------------------------------------------------------------------

def load_frames(seed: int = 1, n: int = 32) -> list[tuple[int, bytes]]:
    """The load sender's frames: ``n`` random 8-byte payloads alternating between :data:`LOAD_IDS`."""
    rng = random.Random(seed)
    return [(LOAD_IDS[i % 2], bytes(rng.randrange(256) for _ in range(8))) for i in range(n)]


def load_frame_rate(percent: float, bitrate: float, frames: list[tuple[int, bytes]]) -> float:
    """Frames/s that fill ``percent`` of ``bitrate`` [bit/s] with ``frames`` (their mean stuffed length)."""
    mean_bits = float(np.mean([frame_bits(i, d) for i, d in frames]))
    return percent / 100.0 * bitrate / mean_bits


def run_bus_load(io: Any, percent: float, *, bitrate: float = 1e6, tick: float = 0.0005,
                 stop: threading.Event | None = None, duration: float | None = None) -> dict[str, Any]:
    """Send load frames on ``io`` (a :class:`hil.transport.FrameIO`) until ``stop`` or ``duration`` [s]; returns counts.

    Frames go out in small bursts every ``tick`` [s] on absolute deadlines (no drift), the burst
    size carrying the fraction over (the average rate is exact).
    """
    import can

    frames = load_frames()
    rate = load_frame_rate(percent, bitrate, frames)
    msgs = [can.Message(arbitration_id=i, data=d, is_extended_id=False) for i, d in frames]
    sent = failed = 0
    owed = 0.0
    t0 = time.perf_counter()
    deadline = t0
    k = 0
    while not (stop is not None and stop.is_set()) and not (duration is not None and deadline - t0 >= duration):
        deadline += tick
        delay = deadline - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        owed += rate * tick
        while owed >= 1.0:
            owed -= 1.0
            if io.send_message(msgs[k % len(msgs)]):
                sent += 1
            else:  # a full queue or a refusing backend: count, keep the pace
                failed += 1
            k += 1
    return {"percent": percent, "frames_per_s": rate, "sent": sent, "failed": failed,
            "seconds": time.perf_counter() - t0}


def bus_load_thread(io: Any, percent: float, *, bitrate: float = 1e6) -> tuple[threading.Thread, threading.Event,
                                                                                  dict[str, Any]]:
    """Start :func:`run_bus_load` in a daemon thread; returns (thread, stop event, result dict)."""
    stop = threading.Event()
    result: dict[str, Any] = {}
    th = threading.Thread(target=lambda: result.update(run_bus_load(io, percent, bitrate=bitrate, stop=stop)),
                          daemon=True, name="bus-load")
    th.start()
    return th, stop, result


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m hil.suites.bench.load``: the bus load sender as a process of its own (two-process runs)."""
    import time as time_mod

    from hil.cli.args import Parser, add_bus_arguments, bus_options_from_args
    from hil.transport import open_frame_io

    ap = Parser(prog="hil-bench-load", description="background CAN load sender")
    add_bus_arguments(ap)
    ap.add_argument("--percent", type=float, required=True, help="share of the bitrate [%%]")
    ap.add_argument("--line-bitrate", type=float, default=1e6, help="bitrate the share refers to [bit/s]")
    ap.add_argument("--duration", type=float, default=None, help="seconds (default: until SIGTERM)")
    args = ap.parse_args(argv)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    io = open_frame_io(bus_options_from_args(args), time_mod.perf_counter)
    try:
        out = run_bus_load(io, args.percent, bitrate=args.line_bitrate, stop=stop, duration=args.duration)
    finally:
        io.shutdown()
    print(out)
    return 0


# -- CPU load ----------------------------------------------------------------------------------------

def _burn(cpu: int | None) -> None:  # pragma: no cover - runs in a child process
    if cpu is not None:
        os.sched_setaffinity(0, {cpu})
    x = 0
    while True:
        x = (x * 1103515245 + 12345) & 0x7FFFFFFF


def start_cpu_load(cpus: Sequence[int], *, prefer_stress_ng: bool = True) -> dict[str, Any]:
    """Busy load on ``cpus``: stress-ng where installed, else our own workers. A handle for :func:`stop_cpu_load`."""
    cpus = list(cpus)
    if not cpus:
        return {"kind": "none", "pids": [], "cpus": [], "note": "no other core to load"}
    exe = shutil.which("stress-ng") if prefer_stress_ng else None
    if exe:
        proc = subprocess.Popen([exe, "--cpu", str(len(cpus)), "--taskset", ",".join(map(str, cpus)), "-q"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        return {"kind": "stress-ng", "procs": [proc], "cpus": cpus}
    ctx = mp.get_context("fork")
    procs = [ctx.Process(target=_burn, args=(c,), daemon=True) for c in cpus]
    for p in procs:
        p.start()
    return {"kind": "python-burner", "procs": procs, "cpus": cpus,
            "note": "stress-ng not installed: busy-looping Python workers"}


def stop_cpu_load(handle: dict[str, Any]) -> None:
    """Stop what :func:`start_cpu_load` started, by PID (stress-ng: its whole process group)."""
    for p in handle.get("procs", []):
        if isinstance(p, subprocess.Popen):
            try:
                os.killpg(p.pid, signal.SIGTERM)  # stress-ng's workers are in the group it leads
            except ProcessLookupError:
                pass
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        else:
            p.terminate()
            p.join(timeout=5)


# -- cyclictest ---------------------------------------------------------------------------------------

def cyclictest_path() -> str | None:
    """The cyclictest executable, or None when rt-tests is not installed."""
    return shutil.which("cyclictest")


def start_cyclictest(interval: float, duration: float, *, cpu: int | None = None, priority: int | None = None,
                     out_path: str) -> subprocess.Popen | None:
    """Start cyclictest at ``interval`` [s] for ``duration`` [s], per-sample output to ``out_path``.

    Same scheduling as the loop: SCHED_FIFO ``priority`` when the loop uses it, else SCHED_OTHER;
    pinned to ``cpu`` when the loop is. None when cyclictest is not installed.
    """
    exe = cyclictest_path()
    if exe is None:
        return None
    loops = max(1, int(duration / interval))
    cmd = [exe, "-m", "-i", str(max(1, round(interval * 1e6))), "-d", "0", "-l", str(loops), "-v"]
    if priority is not None:
        cmd += ["-p", str(priority)]
    if cpu is not None:
        cmd += ["-a", str(cpu)]
    fh = open(out_path, "w")  # noqa: SIM115 - handed to the child, closed in stop_cyclictest's caller
    proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT)
    proc.out_file = fh  # type: ignore[attr-defined]
    return proc


def stop_cyclictest(proc: subprocess.Popen, timeout: float = 5.0) -> None:
    """Wait for cyclictest to finish its loops (SIGINT by PID after ``timeout`` [s])."""
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=2)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    proc.out_file.close()  # type: ignore[attr-defined]


def parse_cyclictest(text: str) -> np.ndarray:
    """Latencies [s] of thread 0 from cyclictest ``-v`` output (lines ``thread: loop: latency_us``)."""
    lat = []
    for line in text.splitlines():
        parts = line.split(":")
        if len(parts) == 3 and parts[0].strip() == "0":
            try:
                lat.append(int(parts[2]) * 1e-6)
            except ValueError:
                continue
    return np.asarray(lat)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
