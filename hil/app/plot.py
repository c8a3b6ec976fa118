"""Plots of a run: theta, x, voltage, the estimate against the truth, and for a swing-up the energy, with
the phases (swinging, balancing) shaded (matplotlib, PNG)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hil.control.controller import Mode
from hil.control.swingup import energy_fraction as swing_energy_fraction
from hil.errors import HilError
from hil.params import CartPole

MAX_POINTS = 200_000  # per line: more is neither visible nor quick to draw
NEEDED = ("t", "theta_est", "theta_meas", "x_est", "voltage", "sample_age")


PHASES = ((Mode.SWING_UP, "swinging up", "tab:orange"), (Mode.BALANCING, "balancing", "tab:green"))


def phase_spans(t: np.ndarray, mode: np.ndarray, which: Mode) -> list[tuple[float, float]]:
    """The (start, end) times [s] of each stretch of rows in mode ``which``."""
    inside = np.concatenate(([False], mode == int(which), [False]))
    edges = np.flatnonzero(np.diff(inside.astype(np.int8)))
    return [(float(t[a]), float(t[b - 1])) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def energy_fraction(cp: CartPole, theta: np.ndarray, theta_dot: np.ndarray) -> np.ndarray:
    """The pendulum's energy relative to upright at rest, over 2 m g l, row by row: 0 upright, -1 hanging at
    rest (:func:`hil.control.swingup.energy_fraction`, the swing-up's own formula)."""
    return np.fromiter((swing_energy_fraction(cp, th, w) for th, w in zip(theta.tolist(), theta_dot.tolist())),
                       float, count=theta.size)


def plot_run(data: dict[str, np.ndarray], path: str | Path, *, title: str = "",
             cartpole: CartPole | None = None) -> None:
    """Write a PNG of a run's telemetry: theta, x, voltage, estimate error (truth columns are drawn when
    present), and, when the run swung up and ``cartpole`` is given, the energy over 2 m g l; the swing-up
    and balancing phases are shaded. At most :data:`MAX_POINTS` points a line (a long run is thinned evenly).
    :class:`HilError` when ``data`` lacks a column the plot needs."""
    missing = [c for c in NEEDED if c not in data]
    if missing:
        raise HilError(f"not a hil telemetry file: no column {', '.join(missing)}")
    step = max(1, -(-data["t"].size // MAX_POINTS))
    data = {k: v[::step] for k, v in data.items()}
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = data["t"] - data["t"][0] if data["t"].size else data["t"]
    truth = "theta_true" in data
    mode = data.get("mode", np.zeros(t.size))
    swung = bool(np.any(mode == int(Mode.SWING_UP)))
    energy = swung and cartpole is not None and "theta_dot_est" in data
    fig, ax = plt.subplots(5 if energy else 4, 1, figsize=(9, 12 if energy else 10), sharex=True)
    ax[0].plot(t, np.degrees(data["theta_est"]), label="estimate")
    ax[0].plot(t, np.degrees(data["theta_meas"]), ".", ms=1, label="measured")
    if truth:
        ax[0].plot(t, np.degrees(data["theta_true"]), "--", label="truth")
    ax[0].set_ylabel("theta [deg]")
    ax[1].plot(t, data["x_est"] * 1e3, label="estimate")
    if truth:
        ax[1].plot(t, data["x_true"] * 1e3, "--", label="truth")
    ax[1].set_ylabel("x [mm]")
    ax[2].plot(t, data["voltage"], label="command")
    ax[2].set_ylabel("V [V]")
    if truth:
        ax[3].plot(t, np.degrees(np.remainder(data["theta_est"] - data["theta_true"] + np.pi, 2 * np.pi) - np.pi),
                   label="theta error [deg]")
        ax[3].plot(t, (data["x_est"] - data["x_true"]) * 1e3, label="x error [mm]")
        ax[3].set_ylabel("estimate - truth")
    else:
        ax[3].plot(t, data["sample_age"] * 1e6, label="sample age [us]")
        ax[3].set_ylabel("sample age [us]")
    if energy:
        assert cartpole is not None
        ax[4].plot(t, energy_fraction(cartpole, data["theta_est"], data["theta_dot_est"]), label="estimate")
        if truth:
            ax[4].plot(t, energy_fraction(cartpole, data["theta_true"], data["theta_dot_true"]), "--", label="truth")
        ax[4].axhline(0.0, color="k", lw=0.5)
        ax[4].set_ylabel("E / 2mgl (0 upright)")
    ax[-1].set_xlabel("t [s]")
    for which, label, colour in PHASES:
        for i, (a, b) in enumerate(phase_spans(t, mode, which) if swung else []):
            for k, axis in enumerate(ax):
                axis.axvspan(a, b, color=colour, alpha=0.12, lw=0, label=label if i == 0 and k == 0 else None)
    for a in ax:
        a.grid(True, alpha=0.3)
        a.legend(loc="upper right", fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
