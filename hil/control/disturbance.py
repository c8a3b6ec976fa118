"""The disturbance observer: the Kalman filter on the model augmented with a force on the cart.

Dry friction is a force on the cart the linear model does not have: it holds a resting cart still and
brakes a moving one by a nearly constant amount. The filter models it as an unknown force d [N] that
changes slowly (a random walk) and enters where the drive's force enters:

    x' = A x + B u + G d,   d' = w_d,   z = C x

with x = [theta, theta_dot, x, x_dot] and G the force input of the voltage model. The controller then
adds the input that cancels the estimate, u = -K x_hat - c d_hat, where G = c B (c = 1/(force per volt)
for a voltage design): the state feedback sees a frictionless cart, and a cart held off centre keeps
getting more force until it breaks loose, like integral action, but through the model so both axes
stay consistent (the pendulum's prediction knows the cart did not move).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hil.errors import DesignError

AUGMENTED_NAMES = ("theta", "theta_dot", "x", "x_dot", "force_disturbance")


@dataclass(frozen=True)
class DisturbanceObserver:
    """The augmented filter's discrete matrices and steady gain (5 states, 2 measurements).

    Ad, Bd, C: the augmented model at the loop period; Qn, Rn: process and measurement covariances;
    K_f: steady measurement-update gain; P: steady prior covariance; cancel_gain: c [input unit per N]
    with G = c B, so u = -c d_hat cancels the estimated force; poles: of the filter.
    """

    Ad: np.ndarray
    Bd: np.ndarray
    C: np.ndarray
    Qn: np.ndarray
    Rn: np.ndarray
    K_f: np.ndarray
    P: np.ndarray
    cancel_gain: float
    poles: np.ndarray


def cancel_gain(B: np.ndarray, G: np.ndarray) -> float:
    """c with G = c B [input unit per N]; :class:`DesignError` when the force does not enter like the input."""
    b, g = np.asarray(B, dtype=float).ravel(), np.asarray(G, dtype=float).ravel()
    c = float(b @ g / (b @ b))
    if not np.allclose(c * b, g, rtol=1e-9, atol=1e-12 * float(np.max(np.abs(g)))):
        raise DesignError("the force on the cart does not enter like the input: no matched disturbance to cancel")
    return c


def make_observer(A: np.ndarray, B: np.ndarray, G: np.ndarray, C: np.ndarray, dt: float, *,
                  force_noise: float, drift_noise: float, Rn: np.ndarray) -> DisturbanceObserver:
    """The augmented Kalman filter at period ``dt`` [s].

    ``force_noise`` [N]: the unmodelled force per sample, as in the plain filter; ``drift_noise`` [N]: how
    much the disturbance force may change per sample (its random walk's step).
    """
    import control

    n = A.shape[0]
    Aa = np.zeros((n + 1, n + 1))
    Aa[:n, :n] = A
    Aa[:n, n:] = G
    Ba = np.vstack([B, [[0.0]]])
    Ga = np.zeros((n + 1, 2))
    Ga[:n, 0:1] = G
    Ga[n, 1] = 1.0
    sysd = control.c2d(control.ss(Aa, np.hstack([Ba, Ga]), np.eye(n + 1), np.zeros((n + 1, 3))), dt, method="zoh")
    Ad, BG = np.asarray(sysd.A), np.asarray(sysd.B)
    Bd, Gd = BG[:, :1], BG[:, 1:]
    Gd[n, 1] = 1.0  # the random walk's step is per sample
    Ca = np.hstack([C, np.zeros((C.shape[0], 1))])
    W = np.diag([force_noise**2, drift_noise**2])
    try:
        _L, P, poles = control.dlqe(Ad, Gd, Ca, W, Rn)
    except Exception as err:  # python-control raises several kinds for an undetectable model
        raise DesignError(f"disturbance observer failed: {err}") from err
    P = np.asarray(P)
    K_f = P @ Ca.T @ np.linalg.inv(Ca @ P @ Ca.T + Rn)
    poles = np.asarray(poles)
    if not np.all(np.abs(poles) < 1):
        raise DesignError(f"disturbance observer is not stable: |poles| {np.abs(poles)}")
    return DisturbanceObserver(Ad=Ad, Bd=Bd, C=Ca, Qn=Gd @ W @ Gd.T, Rn=np.asarray(Rn), K_f=K_f, P=P,
                               cancel_gain=cancel_gain(B, G), poles=poles)


def observer_report(o: DisturbanceObserver) -> dict[str, object]:
    """The observer as plain data (part of ``hil design --json``)."""
    return {"states": list(AUGMENTED_NAMES), "Ad": o.Ad.tolist(), "Bd": o.Bd.tolist(), "C": o.C.tolist(),
            "process_noise": o.Qn.tolist(), "measurement_noise": o.Rn.tolist(), "kalman_gain": o.K_f.tolist(),
            "kalman_covariance": o.P.tolist(), "cancel_gain": o.cancel_gain}


def observer_from_report(rep: dict) -> DisturbanceObserver:
    """Rebuild the observer from :func:`observer_report` output, checked (:class:`DesignError`)."""
    try:
        arr = {k: np.asarray(rep[k], dtype=float) for k in (
            "Ad", "Bd", "C", "process_noise", "measurement_noise", "kalman_gain", "kalman_covariance")}
        c = float(rep["cancel_gain"])
    except (KeyError, TypeError, ValueError) as err:
        raise DesignError(f"design report: not a disturbance observer: {err}") from None
    shapes = {"Ad": (5, 5), "Bd": (5, 1), "C": (2, 5), "process_noise": (5, 5), "measurement_noise": (2, 2),
              "kalman_gain": (5, 2), "kalman_covariance": (5, 5)}
    for key, shape in shapes.items():
        if arr[key].shape != shape or not np.all(np.isfinite(arr[key])):
            raise DesignError(f"design report: disturbance observer {key} must be a finite "
                              f"{shape[0]}x{shape[1]} matrix")
    poles = np.linalg.eigvals((np.eye(5) - arr["kalman_gain"] @ arr["C"]) @ arr["Ad"])
    if not np.all(np.abs(poles) < 1) or not np.isfinite(c):
        raise DesignError("design report: the disturbance observer is not stable")
    return DisturbanceObserver(Ad=arr["Ad"], Bd=arr["Bd"], C=arr["C"], Qn=arr["process_noise"],
                               Rn=arr["measurement_noise"], K_f=arr["kalman_gain"], P=arr["kalman_covariance"],
                               cancel_gain=c, poles=poles)
