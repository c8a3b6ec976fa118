"""``hil sim``: rig and controller in one process on python-can's virtual bus."""

from __future__ import annotations

import argparse
import math
import sys
from typing import Any

from firmware_sim.faults import add_fault_arguments, faults_from_args
from hil.cli.args import (
    EXIT_NOT_BALANCED,
    EXIT_OK,
    MAX_SIM_DURATION_S,
    add_params_arguments,
    check_run_outputs,
    check_x0,
    finite,
    install_stop_signals,
    non_negative,
    number_in,
    params_from_args,
)
from hil.cli.design import add_design_arguments, design_from_args
from hil.cli.report import print_summary, print_swing_up
from hil.errors import HilError
from hil.params import rig_override


def print_timing_and_rig(summary: dict[str, Any]) -> None:
    """The text lines for the timing model, the sensor-to-actuator delay and each rig difference."""
    tm = summary.get("timing_model", {})
    if tm.get("kind") == "bus":
        print(f"{'timing':22s} bus {tm['bitrate_bit_s'] / 1e3:g} kbit/s, {tm['bus_busy_fraction']:.0%} busy "
              f"(foreign {tm['foreign_load']:.0%}), compute {tm['compute_latency_s'] * 1e6:g} us, "
              f"PWM update {tm['pwm_update_period_s'] * 1e6:g} us")
    elif tm:
        print(f"{'timing':22s} {tm['kind']}")
    d = summary.get("sensor_to_actuator_delay_us")
    if d and d.get("commands"):
        print(f"{'sensor_to_actuator_us':22s} p50 {d['p50']:.1f}  max {d['max']:.1f}")
    for diff in summary.get("rig_differences", []):
        print(f"{'rig differs':22s} {diff['key']}: design {diff['design']!r}, rig {diff['rig']!r}")


def register(sub: Any) -> argparse.ArgumentParser:
    """Add ``sim`` to ``hil``'s subparsers."""
    s = sub.add_parser("sim", help="rig + controller in one process on python-can's virtual bus")
    add_params_arguments(s)
    add_design_arguments(s, frozen=True)
    s.add_argument("--duration", type=number_in(1e-3, MAX_SIM_DURATION_S, " s"), default=5.0,
                   help="simulated seconds (default 5, at most a day)")
    s.add_argument("--theta0", type=finite, default=0.2, help="initial pendulum angle from upright [rad]")
    s.add_argument("--x0", type=finite, default=0.0, help="initial cart position [m]")
    s.add_argument("--start", choices=("upright", "hanging"), default="upright",
                   help="hanging: the pendulum starts at rest downwards, theta0 = pi + --perturbation "
                        "(--theta0 is then ignored)")
    s.add_argument("--perturbation", type=finite, default=1e-3, metavar="RAD",
                   help="with --start hanging: the start's offset from hanging [rad] (default 0.001)")
    s.add_argument("--swing-up", action="store_true",
                   help="the controller swings the pendulum up from hanging and catches it (docs/swing-up.md)")
    s.add_argument("--lockstep", action="store_true", help="simulated clock: deterministic, as fast as the CPU")
    s.add_argument("--ideal-timing", action="store_true",
                   help="lock-step without bus timing: every frame arrives at once, commands act at once "
                        "(default: frames cross the modelled bus; docs/rig.md)")
    s.add_argument("--rig-set", dest="rig_overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="change the simulated rig alone, e.g. cartpole.coulomb=0.5; the design keeps --params/--set "
                        "(repeatable; the summary lists the differences)")
    s.add_argument("--bus-load", type=number_in(0.0, 0.95, ""), default=None, metavar="FRACTION",
                   help="lock-step: a foreign node's frames take this share of the bus time (the same as "
                        "--rig-set bus.load=FRACTION; their ID: bus.load_id, default 0x100, wins over ours)")
    s.add_argument("--seed", type=int, default=0, help="random seed (disturbances)")
    s.add_argument("--disturbance", type=non_negative, default=0.0, help="random force on the cart, std [N]")
    s.add_argument("--json", action="store_true", help="print the summary as JSON")
    s.add_argument("--quiet", action="store_true", help="no progress line on stderr")
    s.add_argument("--plot", metavar="FILE.png", help="plot theta, x, V and the estimate against the truth")
    s.add_argument("--trace", metavar="FILE", help="CAN trace (python-can logger; suffix .log/.asc/.blf)")
    s.add_argument("--telemetry", metavar="FILE.csv", help="per-cycle telemetry file")
    add_fault_arguments(s)
    s.add_argument("--recover", action="store_true", help="re-arm after stale data or a limit (see hil run)")
    s.add_argument("--hold", choices=("off", "start", "always"), default="off",
                   help="the simulated assistant holding the pendulum until the driver is enabled (see firmware-sim)")
    s.set_defaults(func=cmd_sim)
    return s


def cmd_sim(args: argparse.Namespace) -> int:
    """``hil sim``."""
    from hil.app.sim import SimConfig, run_sim

    check_run_outputs(args)
    p = params_from_args(args)
    check_x0(args.x0, p)
    rig_sets = list(args.rig_overrides) + ([f"bus.load={args.bus_load!r}"] if args.bus_load is not None else [])
    p_rig = rig_override(p, rig_sets)
    if p_rig is not p:
        check_x0(args.x0, p_rig)
    if args.ideal_timing and not args.lockstep:
        raise HilError("--ideal-timing is a lock-step option (add --lockstep); real-time runs have real timing")
    faults = faults_from_args(args)
    for f in faults:
        if f.start >= args.duration:
            raise HilError(f"fault {f.name} starts at {f.start:g} s, after the run's end (--duration "
                           f"{args.duration:g} s): it would never start")
    d = design_from_args(args, p, "voltage")
    rate = 1.0 / d.dt
    stop_reason = install_stop_signals()
    theta0 = math.pi + args.perturbation if args.start == "hanging" else args.theta0
    cfg = SimConfig(duration=args.duration, theta0=theta0, x0=args.x0, rate=rate, lockstep=args.lockstep,
                    seed=args.seed, disturbance=args.disturbance, trace=args.trace, faults=faults,
                    hold=args.hold, recover=args.recover, ideal_timing=args.ideal_timing,
                    rig_params=p_rig if p_rig is not p else None, telemetry=args.telemetry,
                    status=not args.quiet and sys.stderr.isatty(), swing_up=args.swing_up)
    result = run_sim(p, d, cfg, should_stop=lambda: stop_reason[0] if stop_reason else False)
    if stop_reason:
        result.summary["interrupted_by"] = stop_reason[0]
    if args.plot:
        from hil.app.plot import plot_run

        tel = result.node.telemetry
        plot_run(tel.array(), args.plot, title=f"hil sim: {p.name}, {rate:g} Hz{tel.window_note()}",
                 cartpole=p.cartpole)
    print_summary(result.summary, args.json)
    if not args.json:
        print_timing_and_rig(result.summary)
        print_swing_up(result.summary)
    if stop_reason:
        return EXIT_OK
    return EXIT_OK if result.summary["balanced"] else EXIT_NOT_BALANCED
