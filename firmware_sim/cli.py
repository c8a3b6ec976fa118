"""``firmware-sim``: the simulated rig (encoder node + motor driver + physics) on any python-can bus.

Runs in real time until ``--duration`` or SIGINT/SIGTERM; prints what it sent and received.
Exit codes: 0 normal end, 2 usage or configuration errors (bad parameters, a bus that cannot open).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Sequence

from firmware_sim.faults import add_fault_arguments, faults_from_args
from firmware_sim.rig import Rig, run_realtime
from hil.cli.args import (
    EXIT_OK,
    EXIT_USAGE,
    Parser,
    add_bus_arguments,
    add_params_arguments,
    add_tuning_arguments,
    bus_options_from_args,
    check_output_path,
    check_x0,
    dumps_json,
    finite,
    install_stop_signals,
    non_negative,
    params_from_args,
    positive,
    run_with_closed_pipe_ok,
    tuning_from_args,
)
from hil.errors import HilError
from hil.protocol import default_codec, rig_ids
from hil.timing import RealClock, Tuning, TuningError, tuned
from hil.transport import open_frame_io


def build_parser() -> argparse.ArgumentParser:
    """The ``firmware-sim`` argument parser."""
    p = Parser(prog="firmware-sim", description="Simulated inverted-pendulum rig on a CAN bus.")
    add_bus_arguments(p)
    add_params_arguments(p)
    p.add_argument("--theta0", type=finite, default=0.0, help="initial angle from upright [rad]")
    p.add_argument("--x0", type=finite, default=0.0, help="initial cart position [m]")
    p.add_argument("--start", choices=("upright", "hanging"), default="upright",
                   help="hanging: the pendulum starts at rest downwards, at pi + --perturbation (--theta0 ignored)")
    p.add_argument("--perturbation", type=finite, default=1e-3, metavar="RAD",
                   help="with --start hanging: the start's offset from hanging [rad] (default 0.001)")
    p.add_argument("--duration", type=positive, default=None, help="seconds to run (default: until SIGINT)")
    p.add_argument("--seed", type=int, default=0, help="random seed (disturbances)")
    p.add_argument("--disturbance", type=non_negative, default=0.0, help="random force on the cart, std [N]")
    p.add_argument("--json", action="store_true", help="print the final counters as JSON")
    p.add_argument("--stall-gap", type=positive, default=0.005, metavar="S",
                   help="a gap over this between the rig's own clock reads is a stall of the simulating host: "
                        "the simulated world pauses through it (default 0.005 s; raise it on a slow VM)")
    p.add_argument("--hold", choices=("off", "start", "always"), default="start",
                   help="a simulated assistant holds the pendulum at --theta0 until the driver is enabled: "
                        "'start' only at power-up (default), 'always' also after every disable (so a restarted "
                        "controller can catch it again), 'off' never")
    add_fault_arguments(p)
    t = add_tuning_arguments(p, loop=False)
    t.add_argument("--frame-log", metavar="FILE.csv", default=None,
                   help="write every frame sent and received with its time (CLOCK_MONOTONIC) at exit (hil bench)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``firmware-sim``."""
    args = build_parser().parse_args(argv)
    return run_with_closed_pipe_ok(lambda: _run(args))


def _run(args: argparse.Namespace) -> int:
    stop = install_stop_signals()
    clock = RealClock()
    recorder = None
    try:
        if args.frame_log:
            check_output_path("--frame-log", args.frame_log)
        p = params_from_args(args)
        check_x0(args.x0, p)
        faults = faults_from_args(args)
        tuning = tuning_from_args(args, base=Tuning())  # hil run's reading of --timer-slack-ns/--fifo/--cpu
        if args.frame_log:
            from hil.transport.records import FrameRecorder

            recorder = FrameRecorder()
        io = open_frame_io(bus_options_from_args(args), clock.now, accept=rig_ids(default_codec()),
                           listener=recorder)
    except HilError as err:
        print(f"firmware-sim: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    try:
        theta0 = math.pi + args.perturbation if args.start == "hanging" else args.theta0
        rig = Rig(p, io, theta0=theta0, x0=args.x0, disturbance_std=args.disturbance, seed=args.seed,
                  t0=clock.now(), faults=faults, hold=args.hold)
    except ValueError as err:
        io.shutdown()
        print(f"firmware-sim: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    until = clock.now() + args.duration if args.duration else None
    wall0 = time.perf_counter()
    try:
        with tuned(tuning):
            run_realtime(rig, clock, until=until, should_stop=lambda: bool(stop), max_gap=args.stall_gap)
    except TuningError as err:
        print(f"firmware-sim: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    finally:
        io.shutdown()
        if recorder is not None:
            recorder.save(args.frame_log)
    s = rig.plant.s
    out = {"seconds": time.perf_counter() - wall0, "stopped_by": stop[0] if stop else "duration", **rig.stats(),
           "final": {"theta_rad": s.theta, "x_m": s.x, "at_end_stop": s.at_stop}}
    print(dumps_json(out) if args.json else
          f"firmware-sim: {out['seconds']:.1f} s, sent {out['sent']}, received {out['received']}, "
          f"theta {s.theta:.4f} rad, x {s.x:.4f} m, end-stop impacts {s.impacts}")
    return EXIT_OK


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
