#!/usr/bin/env python3
"""Compare the numbers printed in the two lecture notes with what the code derives from their formulas.

Prints a Markdown table (the one in docs/model.md): ``python3 tools/seed_report.py``. The printed
numbers below are the notes' own, kept here only to compare against; the code never uses them.
"""

from __future__ import annotations

import numpy as np

from hil import params
from hil.control import design, model

# (what, printed in the note, how the code computes it)
PRINTED_000 = {  # as printed, digits kept
    "x_dd per F [m/s^2/N]": "0.44",
    "x_dd per theta [m/s^2/rad]": "-3.33",
    "theta_dd per F [rad/s^2/N]": "-0.4",
    "theta_dd per theta [1/s^2]": "12",
    "x/theta: s^2 coefficient": "-1.1",
    "x/theta: s^0 coefficient": "10",
}
PRINTED_001 = {  # as printed, digits kept
    "A[theta_dd, theta] [1/s^2]": "41.6300",
    "A[x_dd, theta] [m/s^2/rad]": "-0.6099",
    "B[theta_dd] [rad/s^2/N]": "-2.7584",
    "B[x_dd] [m/s^2/N]": "0.6898",
    "theta_dd - a theta = c x_dd: a [1/s^2]": "39.1911",
    "theta_dd - a theta = c x_dd: c [rad/m]": "3.9988",
    "K[theta]": "-82.4246",
    "K[theta_dot]": "-10.7034",
    "K[x]": "-10.0000",
    "K[x_dot]": "-11.8512",
}


def seed_000() -> dict[str, float]:
    """Seed 000's force-input numbers from its formulas (M=2, m=1, 2l=1 m uniform rod, g=10)."""
    fm = model.force_model(params.load("seed-000").cartpole)
    x_theta = model.tf_coefficients(model.transfer_functions(fm)["x/theta"])["num"]
    return {
        "x_dd per F [m/s^2/N]": fm.B[3, 0],
        "x_dd per theta [m/s^2/rad]": fm.A[3, 0],
        "theta_dd per F [rad/s^2/N]": fm.B[1, 0],
        "theta_dd per theta [1/s^2]": fm.A[1, 0],
        "x/theta: s^2 coefficient": x_theta[0],
        "x/theta: s^0 coefficient": x_theta[-1],
    }


def seed_001() -> dict[str, float]:
    """Seed 001's numbers from its formulas (frictionless, as its printed A is) and python-control's lqr."""
    p = params.override(params.load("seed-001"), ["cartpole.b=0"])
    fm = model.force_model(p.cartpole)
    am = model.acceleration_model(p.cartpole)  # the pendulum's equation alone: theta_dd = a theta + c x_dd
    K = design.make_design(p, kind="force").K_c.ravel()
    return {
        "A[theta_dd, theta] [1/s^2]": fm.A[1, 0],
        "A[x_dd, theta] [m/s^2/rad]": fm.A[3, 0],
        "B[theta_dd] [rad/s^2/N]": fm.B[1, 0],
        "B[x_dd] [m/s^2/N]": fm.B[3, 0],
        "theta_dd - a theta = c x_dd: a [1/s^2]": am.A[1, 0],
        "theta_dd - a theta = c x_dd: c [rad/m]": am.B[1, 0],
        "K[theta]": K[0],
        "K[theta_dot]": K[1],
        "K[x]": K[2],
        "K[x_dot]": K[3],
    }


def agrees(printed: str, code: float) -> bool:
    """The code's value matches the printed one to the digits printed (one unit of the last digit)."""
    digits = len(printed.split(".")[1]) if "." in printed else 0
    return abs(code - float(printed)) <= 10.0 ** (-digits) * 1.0001


def rows(printed: dict[str, str], computed: dict[str, float]) -> list[str]:
    """Table rows: quantity, printed, computed, whether they agree."""
    out = []
    for key, note in printed.items():
        code = float(computed[key])
        out.append(f"| {key} | {note} | {code:.6g} | {'yes' if agrees(note, code) else '**no**'} |")
    return out


def main() -> None:
    print("| quantity | printed in the note | the code (from the note's formula) | agrees |")
    print("|---|---|---|---|")
    print("| **seed 000** (M=2, m=1, 2l=1 m, g=10, uniform rod) | | | |")
    print("\n".join(rows(PRINTED_000, seed_000())))
    print("| **seed 001** (M=1.42, m=0.12, l=0.188, J=0.0014, g=9.8; printed A ignores b) | | | |")
    print("\n".join(rows(PRINTED_001, seed_001())))
    p = params.load("seed-001")
    withb = model.force_model(p.cartpole)
    np.set_printoptions(precision=4, suppress=True)
    print()
    print(f"With the note's own b = {p.cartpole.b} N s/m the x_dot column is "
          f"A[theta_dd, x_dot] = {withb.A[1, 3]:.4f}, A[x_dd, x_dot] = {withb.A[3, 3]:.4f} (printed: 0, 0).")


if __name__ == "__main__":
    main()
