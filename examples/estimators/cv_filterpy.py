"""A constant-velocity Kalman filter written with filterpy, the way an outside user would bring one to tikf.

It ignores the master: each instrument's position and velocity are filtered from the PSM samples alone, each
applied at its own tick (a sample older than the newest one used is dropped), and ``now`` is that state carried
forward to the current tick at constant velocity — a delay-aware predictor without a model of the robot.

Run it offline beside the built-ins, and live:

    tikf reproduce --estimator examples/estimators/cv_filterpy.py:ConstantVelocity
    tikf demo --estimator examples/estimators/cv_filterpy.py:ConstantVelocity
"""

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter

POS = {"left": slice(0, 3), "right": slice(19, 22)}  # an instrument's position in a 38-value PSM row


class ConstantVelocity:
    name = "cv"
    accel_var = 0.05  # (m/s²)² — how hard the instrument may accelerate
    sensor_var = 1e-8  # m² — the PSM's position noise (0.1 mm)

    def start(self, trial, model):
        self.dt = 1.0 / trial.rate_hz
        self.filters = {}
        for side in trial.sides:
            kf = KalmanFilter(dim_x=6, dim_z=3)  # state: x, y, z, vx, vy, vz
            kf.x = np.r_[trial.initial_psm[POS[side]], np.zeros(3)]
            kf.P = np.diag([self.sensor_var] * 3 + [0.01] * 3)
            kf.H = np.hstack([np.eye(3), np.zeros((3, 3))])
            kf.R = np.eye(3) * self.sensor_var
            self.filters[side] = kf
        self.at = 0  # the tick the filters' state is at (the newest sample used)

    def _predict(self, kf, steps):
        dt = steps * self.dt
        kf.F = np.block([[np.eye(3), dt * np.eye(3)], [np.zeros((3, 3)), np.eye(3)]])
        kf.Q = Q_discrete_white_noise(dim=2, dt=dt, var=self.accel_var, block_size=3, order_by_dim=False)
        kf.predict()

    def on_command(self, seq, row):
        pass  # this filter does not use the master

    def on_sample(self, sample):
        if sample.seq <= self.at:
            return  # older than the newest sample used: a constant-velocity filter cannot go back
        for side, kf in self.filters.items():
            self._predict(kf, sample.seq - self.at)
            kf.update(sample.row[POS[side]])
        self.at = sample.seq

    def tick(self, k):
        out = {}
        for side, kf in self.filters.items():
            ahead = k - self.at
            F = np.block([[np.eye(3), ahead * self.dt * np.eye(3)], [np.zeros((3, 3)), np.eye(3)]])
            x, P = F @ kf.x, F @ kf.P @ F.T
            if ahead > 0:  # the acceleration the instrument may have had since
                P = P + Q_discrete_white_noise(dim=2, dt=ahead * self.dt, var=self.accel_var, block_size=3,
                                               order_by_dim=False)
            out[side] = {"now": x[:3], "var": np.diag(P)[:3]}
        return out
