"""The state estimator: a filterpy Kalman filter on the discrete model at the loop rate.

Per cycle: ``update(z)`` when a new sample arrived (a lost sample is simply no update: the estimate is
the prediction), then ``predict(u)`` with the command actually sent. The normalised innovation
squared (NIS) of each update is kept, so a stuck or glitching encoder shows up as innovations the
filter did not expect.

After a (re)start from a measurement the filter runs filterpy's full covariance update for
``transient`` samples, so the velocities it cannot measure converge fast from a large initial
uncertainty; then it switches to filterpy's steady-state form (``update_steadystate`` /
``predict_steadystate``) with the gain of the design's Riccati solution, where the covariance has
converged anyway, at a fifth of the cost per cycle. ``steady=False`` never switches.

A design with a disturbance observer (``design.observer``, see :mod:`hil.control.disturbance`) runs the
filter on the augmented model: a fifth state, the force on the cart [N], kept in ``disturbance``.
"""

from __future__ import annotations

import numpy as np
from filterpy.kalman import KalmanFilter

from hil.control.design import Design


class StateEstimator:
    """Kalman filter over x = [theta, theta_dot, x, x_dot] from z = [theta, x]."""

    def __init__(self, design: Design, *, steady: bool = True, transient: int = 100) -> None:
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
        self.initialised = False
        self.state: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  # the present estimate
        self.nis = 0.0
        self.updates = 0
        self.predict_only = 0
        self._u = np.zeros((1, 1))
        self._z = np.zeros((2, 1))

    def reset(self, theta: float, x: float) -> None:
        """Start from a measurement with zero velocities."""
        self.kf.x = np.zeros((self._n, 1))
        self.kf.x[0, 0], self.kf.x[2, 0] = theta, x
        self.kf.P = self._P0.copy()
        self._full_left = self.transient
        self.initialised = True
        self.nis = 0.0
        self._snapshot()

    def update(self, theta: float, x: float) -> None:
        """Measurement update with theta [rad], x [m]."""
        if not self.initialised:
            self.reset(theta, x)
            return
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
        if self.steady:
            S_inv = self._S_inv
        else:
            H = self.kf.H
            S_inv = np.linalg.inv(H @ self.kf.P @ H.T + self.kf.R).tolist()
        return S_inv[0][0] * y0 * y0 + 2.0 * S_inv[0][1] * y0 * y1 + S_inv[1][1] * y1 * y1

    def innovation_sigma(self) -> tuple[float, float]:
        """Standard deviations [rad, m] of the theta and x innovations (steady S, or from the present P)."""
        if self.steady:
            return self._S_sigma
        H = self.kf.H
        S = H @ self.kf.P @ H.T + self.kf.R
        return float(np.sqrt(S[0, 0])), float(np.sqrt(S[1, 1]))

    def skip_update(self) -> None:
        """No sample this cycle: the estimate stays the prediction."""
        self.predict_only += 1

    def predict(self, u: float) -> None:
        """Time update with the applied input u (in the design's input unit)."""
        if not self.initialised:
            return
        self._u[0, 0] = u
        if self.steady:
            if self._full_left == 0:  # just converged: hand over to the steady gain
                self.kf.P = self._P_ss.copy()
                self._full_left = -1
            self.kf.predict_steadystate(u=self._u)
        else:
            self.kf.predict(u=self._u)
        self._snapshot()

    @property
    def steady(self) -> bool:
        """True once the filter runs on the fixed steady-state gain."""
        return self.steady_allowed and self._full_left <= 0

    def _snapshot(self) -> None:
        x = self.kf.x.ravel().tolist()
        self.state = (x[0], x[1], x[2], x[3])
        if self._n == 5:
            self.disturbance = x[4]
