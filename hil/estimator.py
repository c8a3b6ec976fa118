"""The state estimator: a filterpy Kalman filter on the discrete model at the loop rate.

Per cycle: ``update(z)`` when a new sample arrived (a lost sample is simply no update: the estimate is
the prediction), then ``predict(u)`` with the command actually sent. The normalised innovation
squared (NIS) of each update is kept, so a stuck or glitching encoder shows up as innovations the
filter did not expect.

By default the filter runs in filterpy's steady-state form (``update_steadystate`` /
``predict_steadystate``) with the gain the design's Riccati solution gives: the model is time-invariant,
so the covariance converges to that solution anyway, and the cycle costs a fifth of the full
covariance update. ``steady=False`` propagates the covariance every cycle.
"""

from __future__ import annotations

import numpy as np
from filterpy.kalman import KalmanFilter

from hil.design import Design


class StateEstimator:
    """Kalman filter over x = [theta, theta_dot, x, x_dot] from z = [theta, x]."""

    def __init__(self, design: Design, *, steady: bool = True) -> None:
        kf = KalmanFilter(dim_x=4, dim_z=2, dim_u=1)
        kf.F = design.Ad.copy()
        kf.B = design.Bd.copy()
        kf.H = design.model.C.copy()
        kf.Q = design.Qn.copy()
        kf.R = design.Rn.copy()
        kf.K = design.K_f.copy()
        kf.P = design.P.copy()
        self.kf = kf
        self.steady = steady
        C, P, R = design.model.C, design.P, design.Rn
        self._S_inv = np.linalg.inv(C @ P @ C.T + R).tolist()  # steady innovation covariance, inverted
        self._P0 = design.P.copy() + np.diag([1e-4, 1e-2, 1e-6, 1e-4])
        self.initialised = False
        self.state: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  # the present estimate
        self.nis = 0.0
        self.updates = 0
        self.predict_only = 0
        self._u = np.zeros((1, 1))
        self._z = np.zeros((2, 1))

    def reset(self, theta: float, x: float) -> None:
        """Start from a measurement with zero velocities."""
        self.kf.x = np.array([[theta], [0.0], [x], [0.0]])
        self.kf.P = self._P0.copy() if not self.steady else self.kf.P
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
        y0, y1 = y.ravel().tolist()
        self.nis = S_inv[0][0] * y0 * y0 + 2.0 * S_inv[0][1] * y0 * y1 + S_inv[1][1] * y1 * y1
        self.updates += 1
        self._snapshot()

    def skip_update(self) -> None:
        """No sample this cycle: the estimate stays the prediction."""
        self.predict_only += 1

    def predict(self, u: float) -> None:
        """Time update with the applied input u (in the design's input unit)."""
        if not self.initialised:
            return
        self._u[0, 0] = u
        if self.steady:
            self.kf.predict_steadystate(u=self._u)
        else:
            self.kf.predict(u=self._u)
        self._snapshot()

    def _snapshot(self) -> None:
        x = self.kf.x.ravel().tolist()
        self.state = (x[0], x[1], x[2], x[3])
