"""Plots of a run: theta, x, voltage, and the estimate against the truth (matplotlib, PNG)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hil.errors import HilError

MAX_POINTS = 200_000  # per line: more is neither visible nor quick to draw
NEEDED = ("t", "theta_est", "theta_meas", "x_est", "voltage", "sample_age")


def plot_run(data: dict[str, np.ndarray], path: str | Path, *, title: str = "") -> None:
    """Write a 4-panel PNG of a run's telemetry (truth columns are drawn when present); at most
    :data:`MAX_POINTS` points a line (a long run is thinned evenly). :class:`HilError` when ``data`` lacks
    a column the plot needs."""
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
    fig, ax = plt.subplots(4, 1, figsize=(9, 10), sharex=True)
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
        ax[3].plot(t, np.degrees(data["theta_est"] - data["theta_true"]), label="theta error [deg]")
        ax[3].plot(t, (data["x_est"] - data["x_true"]) * 1e3, label="x error [mm]")
        ax[3].set_ylabel("estimate - truth")
    else:
        ax[3].plot(t, data["sample_age"] * 1e6, label="sample age [us]")
        ax[3].set_ylabel("sample age [us]")
    ax[3].set_xlabel("t [s]")
    for a in ax:
        a.grid(True, alpha=0.3)
        a.legend(loc="upper right", fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
