"""What ``hil identify`` writes: a parameter file ``--params`` takes, the JSON summary, the validation plot.

The TOML starts from START (its ``base`` and its own tables, or the preset it names) and sets the identified
values in START's physical terms (:func:`hil.ident.fit.to_params`), each with its 95 % confidence interval
in a comment, and what the data could not separate.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from hil.ident.fit import UNITS, Z95, Fit, combinations, to_params
from hil.params import PRESETS, RigParams, read_toml

NOT_SEPARATED = (
    "M and the rotor's reflected inertia: one moving mass (M_total = M + reflected + m); M = M_total - m - "
    "reflected by START's drive",
    "Kt, Ke, Kg, r: the driver's current fixes R and Ke Kg / r (emf_per_speed), hence the force per volt with "
    "START's Kt/Ke (1 in SI units); Kt, Ke with START's Kg, r; b = b_total - back-EMF damping. Without the "
    "current: force per volt and total damping only, R from START",
    "the cart's absolute scale: from the current (scale_from = current); the motion alone fixes only M_total, "
    "b_total and the friction per force-per-volt (ratios_per_fpv), and without the current the scale rests "
    "on the pendulum's reaction with START's m l (weak: a few percent)",
    "l and J: the swing fixes L_eq = (J + m l^2)/(m l); J = m l (L_eq - l) with START's m and l",
)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v) if isinstance(v, int) else f"{v:.8g}" if math.isfinite(v) else "nan"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")  # pragma: no cover


def start_tables(spec: str) -> dict[str, Any]:
    """The START parameter file's own tables (``base`` and the sections it sets), or ``base = PRESET``."""
    if spec in PRESETS:
        return {"base": spec}
    data = dict(read_toml(spec))
    data.setdefault("base", "default")
    return data


def identified_keys(start: RigParams, result: RigParams) -> dict[str, dict[str, float]]:
    """The keys the identification sets, by section."""
    cp, d = result.cartpole, result.drive
    return {"cartpole": {"M": cp.M, "b": cp.b, "J": cp.J, "coulomb": cp.coulomb, "stiction": cp.stiction,
                         "pivot_damping": cp.pivot_damping, "pivot_coulomb": cp.pivot_coulomb},
            "drive": {"Kt": d.Kt, "Ke": d.Ke, "R": d.R}}


def toml_text(spec: str, start: RigParams, fit: Fit, *, source: str, overrides: list[str]) -> str:
    """The parameter file: START's tables, the identified values, confidence intervals as comments."""
    result = to_params(start, fit.values)
    tables = start_tables(spec)
    keys = identified_keys(start, result)
    lines = [f"# hil identify from {source}, START = {spec}" + (f" with --set {' '.join(overrides)}" if overrides
                                                                 else ""),
             "# identified combinations, value +- 95 % confidence interval (Gauss-Newton covariance):"]
    for k, v in fit.values.items():
        ci = Z95 * fit.std.get(k, math.nan)
        lines.append(f"#   {k:16s} {v:.6g} +- {ci:.2g} {UNITS[k]}")
    if fit.decay:
        lines.append(f"#   free decay: {fit.decay['law']} (peaks {fit.decay['first_peak_rad']:.3f} -> "
                     f"{fit.decay['last_peak_rad']:.3f} rad over {fit.decay['half_cycles']} half cycles)")
    lines.append("# not separable from these data (taken from START):")
    lines += [f"#   {n}" for n in NOT_SEPARATED]
    lines.append(f"base = {_toml_value(tables.pop('base'))}")
    lines.append(f"name = {_toml_value(str(tables.pop('name', start.name)) + '-identified')}")
    sections = dict(tables)
    for sec, vals in keys.items():
        sections[sec] = {**dict(sections.get(sec, {})), **vals}
    for item in overrides:  # START's --set values are part of START
        lhs = item.split("=", 1)[0]
        sec, key = lhs.strip().split(".", 1)
        if key not in keys.get(sec, {}):
            sections.setdefault(sec, {})[key] = getattr(getattr(start, sec), key)
    for sec, vals in sections.items():
        lines.append("")
        lines.append(f"[{sec}]")
        for key, v in vals.items():
            lines.append(f"{key} = {_toml_value(v)}")
    return "\n".join(lines) + "\n"


def summary(fit: Fit, start: RigParams, validation: dict[str, Any], *, truth: RigParams | None = None,
            **extra: Any) -> dict[str, Any]:
    """The JSON summary: each combination with its 95 % interval, the residuals, the validation, the decay;
    with ``truth`` (``--sim-params``), each combination's error against it [%]."""
    out: dict[str, Any] = {
        "identified": {k: {"value": v, "ci95": Z95 * fit.std.get(k, math.nan), "unit": UNITS[k]}
                       for k, v in fit.values.items()},
        "ratios_per_fpv": {k: {"value": v, "ci95": Z95 * fit.ratios_std.get(k, math.nan)}
                           for k, v in fit.ratios.items()},
        "pendulum_frequency_rad_s": math.sqrt(start.cartpole.g / fit.values["L_eq"]),
        "residual_rms_quanta": fit.residual_rms,
        "validation": {k: v for k, v in validation.items() if not k.startswith("_")},
        "free_decay": fit.decay,
        "scale_from": "current" if fit.motor else "pendulum",
        "motor_from_current": fit.motor or None,
        "ci_inflation": fit.inflation,
        "not_separable": list(NOT_SEPARATED),
        "notes": fit.notes,
        **extra,
    }
    if truth is not None:
        tv = combinations(truth)
        out["true"] = tv
        out["recovery_error_pct"] = {k: 100.0 * (fit.values[k] - t) / t if t else None for k, t in tv.items()}
        w_true = math.sqrt(truth.cartpole.g / tv["L_eq"])
        out["recovery_error_pct"]["pendulum_frequency"] = 100.0 * (out["pendulum_frequency_rad_s"] - w_true) / w_true
    return out


def plot(validation: dict[str, Any], path: str | Path, *, title: str = "") -> None:
    """The held-out data against the identified model's simulation: x and theta per window."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    traces = validation.get("_traces", [])
    fig, ax = plt.subplots(2, 1, figsize=(10, 7))
    for w, x, th, keep in traces:
        t = w.t[keep]
        ax[0].plot(t, 1e3 * w.x[keep], "k.", ms=1)
        ax[0].plot(t, 1e3 * x[keep], "r-", lw=1)
        ax[1].plot(t, w.theta[keep] - math.pi, "k.", ms=1)
        ax[1].plot(t, th[keep] - math.pi, "r-", lw=1)
    ax[0].set_ylabel("x [mm]")
    ax[1].set_ylabel("theta - pi [rad]")
    ax[1].set_xlabel("t [s]")
    ax[0].set_title(title or "held-out data (black) against the identified model (red)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
