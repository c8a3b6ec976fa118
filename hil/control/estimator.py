"""The state estimator: a filterpy Kalman filter on the discrete model at the loop rate.

Per cycle: ``update(z)`` when a new sample arrived (a lost sample is simply no update: the estimate is
the prediction), then ``predict(u)`` with the command actually sent. The normalised innovation
squared (NIS) of each update is kept, so a stuck or glitching encoder shows up as innovations the
filter did not expect.

After a (re)start from a measurement the filter runs filterpy's full covariance update for
``transient`` samples, so the velocities it cannot measure converge fast from a large initial
uncertainty; then it switches to filterpy's steady-state form (``update_steadystate`` /
``predict_steadystate``) with the steady covariance and the full update's last gain (the design's
Riccati gain where the covariance has converged; with a slow disturbance state not quite). The steady
steps, x = F x + B u and x += K (z - H x), run in plain Python floats
(:func:`compile_steady`: the matrices written into the code once, zeros left out) instead of filterpy's
numpy calls: a tenth of the cost, the same results to rounding (``float_path=False`` keeps filterpy's
steady steps; the tests hold the two together). ``steady=False`` never switches.

A design with a disturbance observer (``design.observer``, see :mod:`hil.control.disturbance`) runs the
filter on the augmented model: a fifth state, the force on the cart [N], kept in ``disturbance``.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from filterpy.kalman import KalmanFilter

from hil.control.design import Design
from hil.generated import define

SteadyUpdate = Callable[[tuple[float, ...], float, float], tuple[tuple[float, ...], float, float]]
SteadyPredict = Callable[[tuple[float, ...], float], tuple[float, ...]]


def _dot(row: np.ndarray, names: list[str]) -> str:
    """``c0*x0 + c1*x1 ...`` with the row's floats written exactly (``repr``), zero terms left out."""
    terms = [f"{float(c)!r} * {v}" for c, v in zip(row, names) if float(c) != 0.0]
    return " + ".join(terms) if terms else "0.0"


def compile_steady(F: np.ndarray, B: np.ndarray, H: np.ndarray, K: np.ndarray) -> tuple[SteadyUpdate, SteadyPredict]:
    """The steady filter's two steps as plain-float functions over a state tuple.

    ``update(x, z0, z1) -> (x + K y, y0, y1)`` with the innovation y = z - H x; ``predict(x, u) -> F x + B u``.
    The matrices' entries are written into the generated code once, so a cycle is a few dozen float
    operations and no call into numpy.
    """
    n = F.shape[0]
    xs = [f"x{j}" for j in range(n)]
    head = ", ".join(xs) + ","
    upd = ["def update(x, z0, z1):", f"    ({head}) = x",
           f"    y0 = z0 - ({_dot(H[0], xs)})", f"    y1 = z1 - ({_dot(H[1], xs)})",
           "    return (" + ", ".join(f"x{j} + ({_dot(K[j], ['y0', 'y1'])})" for j in range(n)) + ",), y0, y1"]
    pre = ["def predict(x, u):", f"    ({head}) = x",
           "    return (" + ", ".join(f"{_dot(F[j], xs)} + {float(B[j, 0])!r} * u" for j in range(n)) + ",)"]
    scope = define("\n".join(upd) + "\n" + "\n".join(pre) + "\n", "<steady filter>", {})
    return scope["update"], scope["predict"]  # type: ignore[return-value]


class StateEstimator:
    """Kalman filter over x = [theta, theta_dot, x, x_dot] from z = [theta, x]."""

    def __init__(self, design: Design, *, steady: bool = True, transient: int = 100, float_path: bool = True) -> None:
        o = design.observer
        F, B, C, Q, K, P = (design.Ad, design.Bd, design.model.C, design.Qn, design.K_f, design.P) if o is None \
            else (o.Ad, o.Bd, o.C, o.Qn, o.K_f, o.P)
        n = F.shape[0]
        kf = KalmanFilter(dim_x=n, dim_z=2, dim_u=1)
        kf.F = F.copy()
        kf.B = B.copy()
        kf.H = C.copy()
        kf.Q = Q.copy()
        kf.R = design.Rn.copy()
        kf.K = K.copy()
        kf.P = P.copy()
        self.kf = kf
        self.steady_allowed = steady
        R = design.Rn
        S = C @ P @ C.T + R  # steady innovation covariance
        self._S_inv = np.linalg.inv(S).tolist()
        self._S_sigma = (float(np.sqrt(S[0, 0])), float(np.sqrt(S[1, 1])))
        # initial uncertainty: the measured states to their noise, the velocities to 1 rad/s and 0.5 m/s,
        # a disturbance force to the steady uncertainty plus 1 N
        p0 = [design.Rn[0, 0], 1.0, design.Rn[1, 1], 0.25] + ([P[4, 4] + 1.0] if n == 5 else [])
        self._P0 = np.diag(p0)
        self._P_ss = P.copy()
        self._n = n
        self.disturbance = 0.0  # the estimated force on the cart [N] (0 without an observer)
        self.transient = transient
        self._full_left = 0
        self._float_steady = False  # the steady float steps run (set at the hand-over)
        self.initialised = False
        self.state: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  # the present estimate
        self.nis = 0.0
        self.updates = 0
        self.predict_only = 0
        self._u = np.zeros((1, 1))
        self._z = np.zeros((2, 1))
        self.float_path = float_path
        self._compiled: dict[bytes, tuple[SteadyUpdate, SteadyPredict]] = {K.tobytes(): compile_steady(F, B, C, K)}
        self._steady_update, self._steady_predict = self._compiled[K.tobytes()]
        self._xs: tuple[float, ...] | None = None  # the steady state in floats (None: kf.x holds it)

    def reset(self, theta: float, x: float) -> None:
        """Start from a measurement with zero velocities."""
        self.kf.x = np.zeros((self._n, 1))
        self.kf.x[0, 0], self.kf.x[2, 0] = theta, x
        self.kf.P = self._P0.copy()
        self._xs = None
        self._full_left = self.transient
        self._float_steady = False
        self.initialised = True
        self.nis = 0.0
        self._snapshot()

    def _float_update(self, theta: float, x: float) -> None:
        """The steady-state measurement update in floats (the gain fixed, S from the converged filter)."""
        xs = self._xs
        xs, y0, y1 = self._steady_update(xs if xs is not None else self._floats(), theta, x)
        self._xs = xs
        S = self._S_inv
        self.nis = S[0][0] * y0 * y0 + 2.0 * S[0][1] * y0 * y1 + S[1][1] * y1 * y1
        self.updates += 1
        self._publish(xs)

    def _float_predict(self, u: float) -> None:
        """The steady-state time update in floats."""
        xs = self._xs
        self._xs = xs = self._steady_predict(xs if xs is not None else self._floats(), u)
        self._publish(xs)

    def _publish(self, xs: tuple[float, ...]) -> None:
        """The float state ``xs`` as :attr:`state` (and :attr:`disturbance` with an observer)."""
        if self._n == 5:
            self.state = (xs[0], xs[1], xs[2], xs[3])
            self.disturbance = xs[4]
        else:
            self.state = tuple(xs) if type(xs) is not tuple else xs  # type: ignore[assignment]

    def update(self, theta: float, x: float) -> None:
        """Measurement update with theta [rad], x [m]."""
        if self._float_steady and self.initialised:  # steady, in floats: every cycle once converged
            self._float_update(theta, x)
            return
        if not self.initialised:
            self.reset(theta, x)
            return
        if self._full_left == 0 and self.steady_allowed:
            self._hand_over()
        if self._full_left < 0 and self.float_path and self.steady_allowed:  # steady, in floats
            self._float_update(theta, x)
            return
        self._to_kf()
        self._z[0, 0] = theta
        self._z[1, 0] = x
        if self.steady:
            self.kf.update_steadystate(self._z)
            y, S_inv = self.kf.y, self._S_inv
        else:
            self.kf.update(self._z)
            y, S_inv = self.kf.y, np.linalg.inv(self.kf.S).tolist()
            self._full_left -= 1
        y0, y1 = y.ravel().tolist()
        self.nis = S_inv[0][0] * y0 * y0 + 2.0 * S_inv[0][1] * y0 * y1 + S_inv[1][1] * y1 * y1
        self.updates += 1
        self._snapshot()

    def innovation_nis(self, theta: float, x: float) -> float:
        """NIS the measurement (theta, x) would have against the present prediction and its covariance."""
        x_hat = self.state
        y0, y1 = theta - x_hat[0], x - x_hat[2]
        if self.steady_allowed and self._full_left <= 0:  # steady (the property, written out: every cycle)
            S_inv = self._S_inv
        else:
            H = self.kf.H
            S_inv = np.linalg.inv(H @ self.kf.P @ H.T + self.kf.R).tolist()
        return S_inv[0][0] * y0 * y0 + 2.0 * S_inv[0][1] * y0 * y1 + S_inv[1][1] * y1 * y1

    def innovation_sigma(self) -> tuple[float, float]:
        """Standard deviations [rad, m] of the theta and x innovations (steady S, or from the present P)."""
        if self.steady_allowed and self._full_left <= 0:  # steady, as above
            return self._S_sigma
        H = self.kf.H
        S = H @ self.kf.P @ H.T + self.kf.R
        return float(np.sqrt(S[0, 0])), float(np.sqrt(S[1, 1]))

    def skip_update(self) -> None:
        """No sample this cycle: the estimate stays the prediction."""
        self.predict_only += 1

    def predict(self, u: float) -> None:
        """Time update with the applied input u (in the design's input unit)."""
        if self._float_steady and self.initialised:  # steady, in floats: every cycle once converged
            self._float_predict(u)
            return
        if not self.initialised:
            return
        if self._full_left == 0 and self.steady_allowed:
            self._hand_over()
        if self._full_left < 0 and self.float_path and self.steady_allowed:  # steady, in floats
            self._float_predict(u)
            return
        self._to_kf()
        self._u[0, 0] = u
        if self.steady:
            self.kf.predict_steadystate(u=self._u)
        else:
            self.kf.predict(u=self._u)
        self._snapshot()

    @property
    def steady(self) -> bool:
        """True once the filter runs on the fixed steady-state gain."""
        return self.steady_allowed and self._full_left <= 0

    def _hand_over(self) -> None:
        """Converged: from now on the steady covariance, and the gain the full update ended with (``kf.K``,
        which filterpy's steady steps use; it is the design's steady gain once the covariance has converged)
        written into the float steps."""
        self.kf.P = self._P_ss.copy()
        self._full_left = -1
        self._float_steady = self.float_path and self.steady_allowed
        if self.float_path:
            key = self.kf.K.tobytes()
            fns = self._compiled.get(key)
            if fns is None:
                if len(self._compiled) >= 8:
                    self._compiled.clear()
                fns = self._compiled[key] = compile_steady(self.kf.F, self.kf.B, self.kf.H, self.kf.K)
            self._steady_update, self._steady_predict = fns

    def _floats(self) -> tuple[float, ...]:
        """The state as a float tuple (taken from filterpy's ``kf.x`` on the first steady step)."""
        xs = self._xs
        if xs is None:
            xs = self._xs = tuple(self.kf.x.ravel().tolist())
        return xs

    def _to_kf(self) -> None:
        """Hand the float state back to filterpy (when its own steps run again)."""
        if self._xs is not None:
            self.kf.x = np.asarray(self._xs, dtype=float).reshape(-1, 1)
            self._xs = None

    @property
    def x(self) -> tuple[float, ...]:
        """The full present estimate (4 states, or 5 with the disturbance force [N])."""
        return self._xs if self._xs is not None else tuple(self.kf.x.ravel().tolist())

    def _snapshot(self) -> None:
        x = self.kf.x.ravel().tolist()
        self.state = (x[0], x[1], x[2], x[3])
        if self._n == 5:
            self.disturbance = x[4]
