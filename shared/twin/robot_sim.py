"""Physics of the simulated Steady-Hand Eye Robot and the needle-tissue state, with no clock or I/O.

``RobotSim`` integrates joint velocity commands exactly between events: a command takes effect
``latency_s`` after it is sent, the joint velocities follow it with a first-order lag ``servo_tau_s``,
velocity commands beyond the limits are scaled down as a whole (direction kept), positions stop at
the joint limits, and a watchdog stops the robot when commands stop arriving.  After every substep
the tissue state (indentation / puncture) is advanced against the moving eye.  A short history
lets ``truth(t)`` answer for slightly past times (a camera exposure midpoint).
"""

from __future__ import annotations

import bisect
import math

import numpy as np

from shared.kinematics import RobotModel
from shared.twin.config import RobotSimConfig
from shared.twin.eye import EyeGeometry, TissueState
from shared.twin.tool import ToolTruth


def make_truth(model: RobotModel, eye: EyeGeometry, q: np.ndarray, tissue: TissueState, t: float) -> ToolTruth:
    tip = model.tip(q)
    d = model.needle_direction(q)
    pen, _, th = eye.tip_depth(tip, t)
    return ToolTruth(
        time=float(t),
        q=[float(v) for v in q],
        tip=[float(v) for v in tip],
        direction=[float(v) for v in d],
        indentation=float(tissue.indentation),
        punctured=bool(tissue.punctured),
        contact_xy=[float(tissue.contact_xy[0]), float(tissue.contact_xy[1])],
        depth_below_ilm=float(pen),
        depth_in_tissue=float(pen - tissue.indentation) if tissue.punctured else 0.0,
        retina_thickness=float(th),
        eye_offset=[float(v) for v in eye.offset(t)],
    )


def tool_truth_static(rig, q: np.ndarray, t: float, punctured: bool | None = None) -> ToolTruth:
    """Truth for a robot held still at ``q``: tissue state reached by pushing straight in.

    ``punctured=True`` forces the inserted state (the tip went through and was withdrawn to here),
    ``False`` forces indentation without puncture (pen below the threshold), ``None`` decides by the
    threshold.
    """
    eye = rig.eye
    tip = rig.model.tip(q)
    pen, xy, _ = eye.tip_depth(tip, t)
    thr = eye.params.puncture_threshold_m
    res = eye.params.residual_indent_frac * thr
    xy_t = (float(xy[0]), float(xy[1]))
    if pen <= 0:
        tissue = TissueState(0.0, False, xy_t)
    elif punctured is None:
        tissue = TissueState(pen, False, xy_t) if pen < thr else TissueState(res, True, xy_t)
    elif punctured and pen > res:
        tissue = TissueState(res, True, xy_t)
    else:
        tissue = TissueState(min(pen, thr * 0.999), False, xy_t)
    return make_truth(rig.model, eye, q, tissue, t)


class RobotSim:
    def __init__(
        self, model: RobotModel, cfg: RobotSimConfig, eye: EyeGeometry, q0: np.ndarray, t0: float = 0.0
    ) -> None:
        self.model = model
        self.cfg = cfg
        self.eye = eye
        self.q = np.asarray(q0, dtype=np.float64).copy()
        self.v = np.zeros(5)
        self.t = float(t0)
        self.target = np.zeros(5)  # velocity command currently in effect
        self.pending: list[tuple[float, np.ndarray]] = []  # (time it takes effect, qdot)
        self.last_cmd = -math.inf
        self.enabled = False
        self.tissue = eye.step_tissue(TissueState(), model.tip(self.q), self.t)
        self.max_indentation = self.tissue.indentation
        self._ht: list[float] = []
        self._hq: list[np.ndarray] = []
        self._hs: list[TissueState] = []
        self._record()

    # ---- inputs ----
    def limit_velocity(self, qdot: np.ndarray) -> np.ndarray:
        qdot = np.asarray(qdot, dtype=np.float64)
        if qdot.shape != (5,) or not np.all(np.isfinite(qdot)):
            raise ValueError("qdot must be 5 finite joint velocities")
        ratio = float(np.max(np.abs(qdot) / self.model.qd_max))
        return qdot / ratio if ratio > 1.0 else qdot

    def command(self, qdot: np.ndarray, t_sent: float) -> None:
        self.step_to(t_sent)
        if not self.enabled:
            return
        self.pending.append((t_sent + self.cfg.latency_s, self.limit_velocity(qdot)))
        self.last_cmd = t_sent

    def halt(self, t: float) -> None:
        self.step_to(t)
        self.pending.clear()
        self.target = np.zeros(5)
        self.last_cmd = -math.inf

    def set_enabled(self, on: bool, t: float) -> None:
        self.step_to(t)
        self.enabled = bool(on)
        if not on:
            self.pending.clear()
            self.target = np.zeros(5)

    def reset(self, q: np.ndarray, t: float) -> None:
        """Teleport (sim only): the robot stands still at ``q`` at time ``t``."""
        self.t = max(self.t, float(t))
        self.q = np.clip(np.asarray(q, dtype=np.float64), self.model.q_min, self.model.q_max)
        self.v = np.zeros(5)
        self.target = np.zeros(5)
        self.pending.clear()
        self.tissue = self.eye.step_tissue(TissueState(), self.model.tip(self.q), self.t)
        self.max_indentation = self.tissue.indentation
        self._ht, self._hq, self._hs = [], [], []
        self._record()

    # ---- integration ----
    def _record(self) -> None:
        self._ht.append(self.t)
        self._hq.append(self.q.copy())
        self._hs.append(self.tissue)
        n = int(self.cfg.history_s / self.cfg.substep_s)
        if len(self._ht) > 2 * n:
            del self._ht[:-n], self._hq[:-n], self._hs[:-n]

    def step_to(self, t: float) -> None:
        t = float(t)
        tau = self.cfg.servo_tau_s
        while self.t < t - 1e-12:
            watchdog_at = self.last_cmd + self.cfg.watchdog_s
            nxt = min(t, self.t + self.cfg.substep_s)
            if self.pending:
                nxt = min(nxt, max(self.pending[0][0], self.t))
            if watchdog_at > self.t:
                nxt = min(nxt, watchdog_at)
            h = nxt - self.t
            if h > 0:
                u = self.target
                e = math.exp(-h / tau)
                dq = u * h + (self.v - u) * tau * (1.0 - e)
                self.v = u + (self.v - u) * e
                self.q = self.q + dq
                lo, hi = self.model.q_min, self.model.q_max
                hit = (self.q < lo) | (self.q > hi)
                if hit.any():
                    self.q = np.clip(self.q, lo, hi)
                    self.v[hit] = 0.0
                self.t = nxt
                self.tissue = self.eye.step_tissue(self.tissue, self.model.tip(self.q), self.t)
                self.max_indentation = max(self.max_indentation, self.tissue.indentation)
                self._record()
            while self.pending and self.pending[0][0] <= self.t + 1e-12:
                self.target = self.pending.pop(0)[1]
            if self.t >= self.last_cmd + self.cfg.watchdog_s - 1e-12:
                self.target = np.zeros(5)

    # ---- outputs ----
    def measured_q(self) -> np.ndarray:
        res = np.array([self.cfg.encoder_res_m] * 3 + [self.cfg.encoder_res_rad] * 2)
        return np.round(self.q / res) * res

    def state_at(self, t: float) -> tuple[np.ndarray, TissueState, float]:
        if t >= self.t:
            self.step_to(t)
            return self.q.copy(), self.tissue, self.t
        i = bisect.bisect_right(self._ht, t) - 1
        if i < 0:
            return self._hq[0].copy(), self._hs[0], self._ht[0]
        if i + 1 < len(self._ht):
            t0, t1 = self._ht[i], self._ht[i + 1]
            a = (t - t0) / (t1 - t0) if t1 > t0 else 0.0
            return (1 - a) * self._hq[i] + a * self._hq[i + 1], self._hs[i], t
        return self._hq[i].copy(), self._hs[i], t

    def truth(self, t: float) -> ToolTruth:
        q, tissue, tt = self.state_at(t)
        return make_truth(self.model, self.eye, q, tissue, tt)
