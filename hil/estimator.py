"""The state estimator: a filterpy Kalman filter on the discrete model at the loop rate.

Per cycle: ``update(z)`` when a new sample arrived (a lost sample is simply no update: the estimate is
the prediction), then ``predict(u)`` with the command actually sent. The normalised innovation
squared (NIS) of each update is kept, so a stuck or glitching encoder shows up as innovations the
filter did not expect.
"""

from __future__ import annotations

import numpy as np
from filterpy.kalman import KalmanFilter

from hil.design import Design


class StateEstimator:
    """Kalman filter over x = [theta, theta_dot, x, x_dot] from z = [theta, x]."""

    def __init__(self, design: Design) -> None:
        kf = KalmanFilter(dim_x=4, dim_z=2, dim_u=1)
        kf.F = design.Ad.copy()
        kf.B = design.Bd.copy()
        kf.H = design.model.C.copy()
        kf.Q = design.Qn.copy()
        kf.R = design.Rn.copy()
        self.kf = kf
        self._P0 = design.P.copy() + np.diag([1e-4, 1e-2, 1e-6, 1e-4])
        self.initialised = False
        self.nis = 0.0
        self.updates = 0
        self.predict_only = 0
        self._u = np.zeros((1, 1))
        self._z = np.zeros((2, 1))

    def reset(self, theta: float, x: float) -> None:
        """Start from a measurement with zero velocities."""
        self.kf.x = np.array([[theta], [0.0], [x], [0.0]])
        self.kf.P = self._P0.copy()
        self.initialised = True
        self.nis = 0.0

    def update(self, theta: float, x: float) -> None:
        """Measurement update with theta [rad], x [m]."""
        if not self.initialised:
            self.reset(theta, x)
            return
        self._z[0, 0] = theta
        self._z[1, 0] = x
        self.kf.update(self._z)
        y, S = self.kf.y, self.kf.S
        self.nis = float((y.T @ np.linalg.solve(S, y))[0, 0])
        self.updates += 1

    def skip_update(self) -> None:
        """No sample this cycle: the estimate stays the prediction."""
        self.predict_only += 1

    def predict(self, u: float) -> None:
        """Time update with the applied input u (in the design's input unit)."""
        if not self.initialised:
            return
        self._u[0, 0] = u
        self.kf.predict(u=self._u)

    @property
    def state(self) -> tuple[float, float, float, float]:
        """The present estimate (theta, theta_dot, x, x_dot)."""
        x = self.kf.x
        return (float(x[0, 0]), float(x[1, 0]), float(x[2, 0]), float(x[3, 0]))
