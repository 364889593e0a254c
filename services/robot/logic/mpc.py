"""Linear time-varying MPC of the needle tip with the remote centre of motion, solved by Clarabel.

Formulation (one sparse QP per control cycle, horizon N, step dt):

* State ``x_k = [p_k, d_k]``: tip position and needle direction (handle -> tip) in the robot's
  spatial frame.  Input ``u_k = [nu_k, omega_k]``: the tip's linear velocity in the tool frame
  (3) and the angular velocity about the tool's x and y axes (2).  There is no input about the
  needle axis, so "no spin about the tool axis" holds by construction (the robot has 5 joints).
* Dynamics, linearised along a nominal trajectory (the previous plan, shifted by one step, rolled
  out exactly): ``p_{k+1} = p_k + dt Rb_k nu_k`` and ``d' = w x d`` with ``w = Rb_k [omega; 0]``,
  i.e. ``d_{k+1} = d_k + dt Rb_k [-omega_y, omega_x, 0]`` plus the rollout's residual.  ``Rb_k``
  is the nominal tool orientation.
* RCM: the offset ``e(p, d) = (I - d d^T)(p_rcm - p)`` of the sclera entry point from the needle
  axis, linearised at the nominal, projected on the two axes perpendicular to the needle, is an
  equality ``e_k = rho^k e_0 + sigma_k`` (``rho`` = ``rcm_contraction``): a hard one-step
  correction is infeasible with rate limits, a contraction is not -- for small errors.  From rest
  the acceleration bounds cap how fast the axis can move, so an error of a few tens of µm
  (after a pause, a bump, a manual entry) makes even the contraction infeasible and the QP would
  fail every cycle, leaving the robot stuck with the error.  ``sigma_k`` is an elastic variable
  with a very large quadratic weight (``w_elastic``): zero to numerical precision whenever the
  contraction is feasible (its multiplier / ``w_elastic`` is ~1e-11 m), and otherwise the error
  shrinks as fast as the bounds allow.
* Insertion/retraction: the tip's offset from the insertion line (two perpendicular axes) is an
  equality ``f_k = rho_line^k f_0 + sigma_k`` (same elastic treatment), so the needle moves only
  along its own axis.
* Cost: tip tracking of the goal (stage and terminal), direction tracking only when there is no
  RCM, effort ``u^T W u`` and effort rate ``du^T W_d du`` (from the last command sent).
* Bounds: tool-frame velocity boxes (axial bound lowered while inserting), tool-frame
  acceleration boxes (on ``du/dt``), joint velocity limits through the tool-twist -> joint map at
  the current pose, and a depth half-space ``n . p <= c`` with a heavily penalised slack (the
  independent supervisor holds the hard depth guard).
* Delay: the state is predicted over the commands still in flight (``delay_steps``) before
  planning, so the first planned input is the one that will actually take effect next.
* Failure: an infeasible, failed or late solve replays the shifted previous plan (zero velocity when
  there is none yet: the first cycle, or the first after a hold) for at most ``max_fallback_steps``
  cycles, then commands zero velocity (source ``"stop"``).

Internally lengths are in mm (velocities mm/s) to keep the QP well scaled; inputs and outputs
are SI.  Matrices are CSC with a fixed sparsity pattern per constraint structure, P is its upper
triangle, equalities use ``ZeroConeT``, no bound is infinite, so ``update()`` reuses the solver.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import cast

import clarabel
import numpy as np
import scipy.sparse as sp

from services.robot.logic.kinematics import Kinematics, axis_offset, perpendicular_basis, rodrigues
from services.robot.logic.settings import MPCSettings
from services.robot.logic.types import HalfSpace, JointVelocityCommand, MotionTarget

MM = 1e3  # m -> internal mm
NX, NU = 6, 5
_FAR_MM = 1e4  # an inactive depth limit sits this far away (finite: update() needs finite bounds)
_OK = ("Solved", "AlmostSolved")


@dataclass(frozen=True)
class MPCOutput:
    command: JointVelocityCommand
    status: str  # Clarabel status, or "fallback"/"stopped" wording when the solve failed
    solve_time_s: float  # how long this cycle's Clarabel solve took (monotonic clock)
    iterations: int
    plan_m: np.ndarray  # (N, 3) planned tip positions
    q_predicted: np.ndarray  # the state the plan starts from (measured + commands in flight)
    rcm_error_m: float | None  # at the predicted start state
    line_error_m: float | None
    goal_distance_m: float


class _Pattern:
    """Fixed COO pattern -> CSC with a cached permutation (values change, structure does not)."""

    def __init__(self, rows: np.ndarray, cols: np.ndarray, shape: tuple[int, int]) -> None:
        self.order = np.lexsort((rows, cols))
        self.indices = rows[self.order].astype(np.int64)
        counts = np.bincount(cols, minlength=shape[1])
        self.indptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self.shape = shape

    def csc(self, data: np.ndarray) -> sp.csc_matrix:
        return sp.csc_matrix((data[self.order], self.indices, self.indptr), shape=self.shape)

    def values(self, data: np.ndarray) -> np.ndarray:
        return data[self.order]


class _Blocks:
    """Collects batches of equally shaped dense blocks of a sparse matrix in a deterministic order.

    With ``index=False`` only the values are collected (the pattern is already cached), which
    keeps the per-cycle Python work small.
    """

    def __init__(self, index: bool = True) -> None:
        self.index = index
        self.rows: list[np.ndarray] = []
        self.cols: list[np.ndarray] = []
        self.vals: list[np.ndarray] = []

    def add(self, r0: np.ndarray | int, c0: np.ndarray | int, blocks: np.ndarray) -> None:
        """Blocks ``blocks[i]`` (K x nr x nc, or one nr x nc block for all K) with top-left corners
        ``(r0[i], c0[i])``."""
        r0, c0 = np.atleast_1d(r0), np.atleast_1d(c0)
        blocks = np.asarray(blocks, dtype=float)
        if blocks.ndim == 2:
            blocks = np.broadcast_to(blocks, (len(r0), *blocks.shape))
        self.vals.append(blocks.ravel())
        if self.index:
            _, nr, nc = blocks.shape
            shape = blocks.shape
            self.rows.append(np.broadcast_to(r0[:, None, None] + np.arange(nr)[None, :, None], shape).ravel())
            self.cols.append(np.broadcast_to(c0[:, None, None] + np.arange(nc)[None, None, :], shape).ravel())

    def diag(self, r0: np.ndarray | int, c0: np.ndarray | int, values: np.ndarray) -> None:
        """Diagonal blocks ``diag(values[i])`` (K x n, or one length-n vector for all K) at ``(r0[i], c0[i])``."""
        r0, c0 = np.atleast_1d(r0), np.atleast_1d(c0)
        values = np.asarray(values, dtype=float)
        if values.ndim == 1:
            values = np.broadcast_to(values, (len(r0), len(values)))
        self.vals.append(values.ravel())
        if self.index:
            idx = np.arange(values.shape[1])[None, :]
            self.rows.append(np.broadcast_to(r0[:, None] + idx, values.shape).ravel())
            self.cols.append(np.broadcast_to(c0[:, None] + idx, values.shape).ravel())

    def values(self) -> np.ndarray:
        return np.concatenate(self.vals)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return (np.concatenate(self.rows), np.concatenate(self.cols), np.concatenate(self.vals))


# ---- QP assembly: one block of constraint rows each, written into A and b from ``row`` on -----------
# Every block family is added for all horizon steps at once (step index k along the first axis).


def _rollout(pose0, nominal: np.ndarray, N: int, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nominal rollout (exact integration of the shifted previous plan): orientations ``Rb``, tip
    positions ``pb`` (mm) and needle directions ``db``, for steps 0..N."""
    Rb = np.empty((N + 1, 3, 3))
    pb = np.empty((N + 1, 3))
    Rb[0], pb[0] = pose0.R, pose0.p * MM
    for k in range(N):
        nu, om = nominal[k, :3], nominal[k, 3:]
        pb[k + 1] = pb[k] + dt * Rb[k] @ nu
        Rb[k + 1] = rodrigues(dt * (Rb[k][:, :2] @ om)) @ Rb[k]
    db = -Rb[:, :, 2]
    return Rb, pb, db


def _dynamics_rows(
    A: _Blocks, bvec: np.ndarray, Rb: np.ndarray, pb: np.ndarray, db: np.ndarray, nominal: np.ndarray, N: int, dt: float
) -> int:
    """Dynamics: x_{k+1} - x_k - B_k u_k = c_k, from row 0; returns the next free row."""
    k = np.arange(N)
    rows, xo, uo = NX * k, NX * k, NX * N + NU * k
    R = Rb[:N]
    A.diag(rows, xo, np.ones(NX))
    A.diag(rows[1:], xo[1:] - NX, -np.ones(NX))
    A.add(rows, uo, -dt * R)  # p rows, nu columns
    Bw = dt * np.stack([R[:, :, 1], -R[:, :, 0]], axis=2)  # (N, 3, 2): d rows, omega columns
    A.add(rows + 3, uo + 3, -Bw)
    c = np.zeros((N, NX))
    c[:, 3:] = db[1:] - db[:-1] - np.einsum("kij,kj->ki", Bw, nominal[:, 3:])
    c[0] += np.concatenate([pb[0], db[0]])
    bvec[: NX * N] = c.ravel()
    return NX * N


def _elastic_rows(A: _Blocks, row: int, elastic: int, N: int) -> tuple[np.ndarray, np.ndarray, int]:
    """Two equality rows per step k = 1..N, each with its own elastic variable: their first rows, the
    steps' state columns, and the next free elastic variable."""
    k = np.arange(N)
    rows = row + 2 * k
    A.diag(rows, elastic + 2 * k, -np.ones(2))
    return rows, NX * k, elastic + 2 * N


def _rcm_rows(
    A: _Blocks,
    bvec: np.ndarray,
    row: int,
    elastic: int,
    c_mm: np.ndarray,
    Rb: np.ndarray,
    pb: np.ndarray,
    db: np.ndarray,
    N: int,
    rho: float,
) -> tuple[int, int]:
    """RCM at ``c_mm``: G^T (e_bar + Ep dp + Ed dd) = rho^k G^T e0, each row with an elastic variable;
    returns the next free row and elastic variable."""
    e0 = axis_offset(c_mm, pb[0], db[0])
    d, p = db[1:], pb[1:]
    r = c_mm - p
    rd = np.einsum("ki,ki->k", r, d)
    e_bar = r - rd[:, None] * d
    eye = np.eye(3)[None]
    Ep = -(eye - d[:, :, None] * d[:, None, :])
    Ed = -(d[:, :, None] * r[:, None, :] + rd[:, None, None] * eye)
    Gt = Rb[1:, :, :2].transpose(0, 2, 1)  # (N, 2, 3)
    rows, xo, elastic = _elastic_rows(A, row, elastic, N)
    A.add(rows, xo, Gt @ Ep)
    A.add(rows, xo + 3, Gt @ Ed)
    lin = e_bar - np.einsum("kij,kj->ki", Ep, p) - np.einsum("kij,kj->ki", Ed, d)
    rho_k = rho ** np.arange(1, N + 1)
    bvec[row : row + 2 * N] = (rho_k[:, None] * (Gt @ e0) - np.einsum("kij,kj->ki", Gt, lin)).ravel()
    return row + 2 * N, elastic


def _line_rows(
    A: _Blocks,
    bvec: np.ndarray,
    row: int,
    elastic: int,
    origin: np.ndarray,
    direction: np.ndarray,
    pb: np.ndarray,
    N: int,
    rho: float,
) -> tuple[int, int]:
    """Insertion line: F^T (p_k - o) = rho^k F^T (p_0 - o), each row with an elastic variable; returns the
    next free row and elastic variable."""
    o = np.asarray(origin, float) * MM
    F = perpendicular_basis(np.asarray(direction, float))
    f0 = F.T @ (pb[0] - o)
    rows, xo, elastic = _elastic_rows(A, row, elastic, N)
    A.add(rows, xo, F.T)
    rho_k = rho ** np.arange(1, N + 1)
    bvec[row : row + 2 * N] = (F.T @ o + rho_k[:, None] * f0).ravel()
    return row + 2 * N, elastic


def _input_rows(
    A: _Blocks,
    bvec: np.ndarray,
    row: int,
    N: int,
    nj: int,
    M_qp: np.ndarray,
    u_prev: np.ndarray,
    umax: np.ndarray,
    dumax: np.ndarray,
    qd_max: np.ndarray,
) -> int:
    """Tool-frame velocity and acceleration boxes per step (the first against ``u_prev``), joint velocity
    limits over the first ``nj`` steps; returns the next free row.  Step k's rows: velocity box (+, -),
    acceleration box (+, -), then for k < nj joint limits (+, -), NU rows each."""
    k = np.arange(N)
    off = row + 4 * NU * k + 2 * NU * np.minimum(k, nj)
    uo = NX * N + NU * k
    one = np.ones(NU)
    A.diag(off, uo, one)
    A.diag(off + NU, uo, -one)
    A.diag(off + 2 * NU, uo, one)
    A.diag(off + 3 * NU, uo, -one)
    A.diag(off[1:] + 2 * NU, uo[1:] - NU, -one)
    A.diag(off[1:] + 3 * NU, uo[1:] - NU, one)
    A.add(off[:nj] + 4 * NU, uo[:nj], M_qp)
    A.add(off[:nj] + 5 * NU, uo[:nj], -M_qp)
    b = np.zeros((N, 6 * NU))
    b[:, : 2 * NU] = np.concatenate([umax, umax])
    b[:, 2 * NU : 4 * NU] = np.concatenate([dumax, dumax])
    b[0, 2 * NU : 4 * NU] += np.concatenate([u_prev, -u_prev])
    b[:nj, 4 * NU :] = np.concatenate([qd_max, qd_max])
    width = 4 * NU + 2 * NU * (k < nj)
    mask = np.arange(6 * NU)[None, :] < width[:, None]
    end = row + 4 * NU * N + 2 * NU * nj
    bvec[row:end] = b[mask]
    return end


def _depth_rows(A: _Blocks, bvec: np.ndarray, row: int, N: int, depth_limit: HalfSpace | None) -> int:
    """Depth half-space n . p_k <= c with a non-negative slack per step (far away when there is no limit);
    returns the next free row."""
    if depth_limit is not None:
        n_vec = np.asarray(depth_limit.normal, float)
        c_lim = depth_limit.offset * MM
    else:
        n_vec, c_lim = np.array([0.0, 0.0, -1.0]), _FAR_MM
    k = np.arange(N)
    rows, so = row + 2 * k, 11 * N + k
    A.add(rows, NX * k, n_vec[None, :])
    A.diag(rows, so, -np.ones(1))
    A.diag(rows + 1, so, -np.ones(1))
    bvec[row : row + 2 * N : 2] = c_lim
    bvec[row + 1 : row + 2 * N : 2] = 0.0
    return row + 2 * N


class MPCController:
    """Receding-horizon tip controller: ``step(t, q, target) -> MPCOutput`` once per cycle."""

    def __init__(
        self,
        settings: MPCSettings | None = None,
        kinematics: Kinematics | None = None,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        """``clock`` (seconds, monotonic) times each solve against ``solve_time_limit_s``."""
        self.s = settings or MPCSettings()
        self.kin = kinematics or Kinematics()
        self.clock = clock
        if self.s.horizon < 2:
            raise ValueError("horizon must be at least 2")
        self.N = int(self.s.horizon)
        self.dt = self.s.dt
        self.reset()

    # ---- public ------------------------------------------------------------------------------

    def reset(self) -> None:
        self._pending: deque[np.ndarray] = deque(np.zeros(5) for _ in range(self.s.delay_steps))
        self._last_sent = np.zeros(5)
        self._plan_u: np.ndarray | None = None
        self._plan_age = 0
        self._key: tuple | None = None
        self._solver: clarabel.DefaultSolver | None = None
        self._pattern: _Pattern | None = None
        self._cones: list | None = None

    def notify_sent(self, qdot: np.ndarray) -> None:
        """Tell the MPC what actually went to the driver this cycle (after the supervisor)."""
        qdot = np.asarray(qdot, dtype=float).copy()
        self._last_sent = qdot
        if self._pending:
            self._pending[-1] = qdot

    def idle(self, qdot_sent: np.ndarray) -> None:
        """A cycle without planning (the robot holds): keep the delay model, drop the plan."""
        qdot = np.asarray(qdot_sent, dtype=float).copy()
        if self._pending:
            self._pending.popleft()
            self._pending.append(qdot)
        self._last_sent = qdot
        self._plan_u, self._plan_age = None, 0

    def step(self, t: float, q: np.ndarray, target: MotionTarget) -> MPCOutput:
        s, N, dt = self.s, self.N, self.dt
        q = np.asarray(q, dtype=float)
        q0 = q + dt * np.sum(np.array(self._pending), axis=0) if self._pending else q.copy()
        pose0 = self.kin.measured_cp(q0)
        M = self.kin.tool_twist_map(q0)
        M_qp = M.copy()
        M_qp[:, :3] /= MM
        u_prev = self.kin.tool_twist_of(q0, self._last_sent)
        u_prev[:3] *= MM

        nominal = self._nominal_inputs()
        rcm_err = line_err = None
        try:
            z, info = self._solve(q0, pose0, M_qp, u_prev, nominal, target)
        except (ValueError, RuntimeError, np.linalg.LinAlgError) as exc:  # pragma: no cover - defensive
            z, info = None, (f"error: {exc}", 0.0, 0)
        status, solve_time, iters = info
        if target.rcm is not None:
            rcm_err = float(np.linalg.norm(axis_offset(np.asarray(target.rcm, float), pose0.p, pose0.d)))
        if target.on_line:
            # on_line: a target along a line (MotionTarget.along_line) has its origin and direction
            line_err = float(
                np.linalg.norm(
                    axis_offset(pose0.p, cast(np.ndarray, target.line_origin), cast(np.ndarray, target.line_direction))
                )
            )

        if z is not None:
            U = z[NX * N : NX * N + NU * N].reshape(N, NU)
            X = z[: NX * N].reshape(N, NX)
            self._plan_u, self._plan_age = U.copy(), 0
            u0, source, age = U[0], "mpc", 0
            plan = X[:, :3] / MM
        elif self._plan_age < s.max_fallback_steps:
            self._plan_age += 1
            # Nothing planned yet (the first cycle, or the first after a hold): stand still, as the hold did.
            u0 = self._plan_u[min(self._plan_age, N - 1)] if self._plan_u is not None else np.zeros(NU)
            source, age = "fallback", self._plan_age
            plan = np.repeat(pose0.p[None], N, axis=0)
            status = f"{status}; fallback {age}/{s.max_fallback_steps}"
        else:
            self._plan_age = min(self._plan_age + 1, s.max_fallback_steps + 1)
            u0, source, age = np.zeros(NU), "stop", s.max_fallback_steps + 1
            plan = np.repeat(pose0.p[None], N, axis=0)
            status = f"{status}; stopped after {s.max_fallback_steps} fallback steps"

        qdot, _ = self.kin.scale_to_limits(M_qp @ u0)
        twist = self.kin.twist(q0, qdot)
        cmd = JointVelocityCommand(t, qdot, source, age, twist)
        self._last_sent = qdot.copy()
        if self._pending:
            self._pending.popleft()
            self._pending.append(qdot.copy())
        return MPCOutput(
            cmd,
            status,
            solve_time,
            iters,
            plan,
            q0,
            rcm_err,
            line_err,
            float(np.linalg.norm(np.asarray(target.position) - pose0.p)),
        )

    # ---- internals ---------------------------------------------------------------------------

    def _nominal_inputs(self) -> np.ndarray:
        N = self.N
        if self._plan_u is None:
            return np.zeros((N, NU))
        shift = self._plan_age + 1
        U = self._plan_u[min(shift, N - 1) :]
        if len(U) < N:
            U = np.vstack([U, np.repeat(U[-1:], N - len(U), axis=0)])
        return U

    def _joint_steps(self) -> int:
        n = self.s.joint_limit_steps
        return self.N if n is None else max(1, min(int(n), self.N))

    def _bounds(self, on_line: bool) -> tuple[np.ndarray, np.ndarray]:
        s = self.s
        axial = s.insert_speed_m_s if on_line else s.v_axial_max_m_s
        umax = np.array([s.v_lateral_max_m_s * MM, s.v_lateral_max_m_s * MM, axial * MM, s.w_max_rad_s, s.w_max_rad_s])
        dumax = self.dt * np.array([s.a_max_m_s2 * MM] * 3 + [s.alpha_max_rad_s2] * 2)
        return umax, dumax

    def _n_vars(self, rcm_on: bool, line_on: bool) -> int:
        return 12 * self.N + 2 * self.N * (int(rcm_on) + int(line_on))

    def _cost(self, rcm_on: bool, line_on: bool) -> sp.csc_matrix:
        s, N = self.s, self.N
        use_dir = not rcm_on
        nz = self._n_vars(rcm_on, line_on)
        diag = np.zeros(nz)
        for k in range(1, N + 1):
            xo = (k - 1) * NX
            diag[xo : xo + 3] = 2 * (s.w_position + (s.w_terminal if k == N else 0.0))
            if use_dir:
                diag[xo + 3 : xo + 6] = 2 * s.w_direction
        wu = np.array([s.w_v] * 3 + [s.w_w] * 2)
        wd = np.array([s.w_dv] * 3 + [s.w_dw] * 2)
        b = _Blocks()
        for k in range(N):
            uo = NX * N + NU * k
            diag[uo : uo + NU] = 2 * wu + 2 * wd * (2.0 if k < N - 1 else 1.0)
            if k >= 1:
                b.diag(uo - NU, uo, -2 * wd)  # upper triangle: row u_{k-1}, column u_k
        diag[11 * N : 12 * N] = 2 * s.w_slack_quadratic
        diag[12 * N :] = 2 * s.w_elastic
        b.diag(0, 0, diag)
        rows, cols, vals = b.arrays()
        return sp.csc_matrix((vals, (rows, cols)), shape=(nz, nz))

    def _solve(self, q0, pose0, M_qp, u_prev, nominal, target: MotionTarget):
        """Build this cycle's QP (equalities, then inequalities, then the linear cost) and solve it:
        ``(z, (status, solve_time_s, iterations))`` with ``z`` None when there is no usable solution."""
        s, N, dt = self.s, self.N, self.dt
        rcm_on = target.rcm is not None
        line_on = target.on_line
        key = (rcm_on, line_on)
        Rb, pb, db = _rollout(pose0, nominal, N, dt)

        nz = self._n_vars(rcm_on, line_on)
        elastic = 12 * N  # next free elastic variable (one per RCM / line equality row)
        n_eq = 6 * N + (2 * N if rcm_on else 0) + (2 * N if line_on else 0)
        nj = self._joint_steps()
        n_in = 20 * N + 10 * nj + 2 * N
        rebuild = key != self._key or self._solver is None
        A = _Blocks(index=rebuild)
        bvec = np.zeros(n_eq + n_in)
        row = _dynamics_rows(A, bvec, Rb, pb, db, nominal, N, dt)
        if rcm_on:
            row, elastic = _rcm_rows(
                A, bvec, row, elastic, np.asarray(target.rcm, float) * MM, Rb, pb, db, N, s.rcm_contraction
            )
        if line_on:
            row, elastic = _line_rows(
                A,
                bvec,
                row,
                elastic,
                cast(np.ndarray, target.line_origin),
                cast(np.ndarray, target.line_direction),
                pb,
                N,
                s.line_contraction,
            )
        assert row == n_eq
        # Inequalities (A z <= b).
        umax, dumax = self._bounds(line_on)
        row = _input_rows(A, bvec, row, N, nj, M_qp, u_prev, umax, dumax, self.kin.qd_max)
        row = _depth_rows(A, bvec, row, N, target.depth_limit)
        assert row == n_eq + n_in

        qvec = self._linear_cost(nz, target, db, u_prev, use_dir=not rcm_on)
        if rebuild:
            self._build_solver(key, A, bvec, qvec, n_eq, n_in, nz)
        else:
            # Not rebuilding: the solver and its pattern were built for this key.
            solver, pattern = cast(clarabel.DefaultSolver, self._solver), cast(_Pattern, self._pattern)
            solver.update(q=qvec, A=pattern.values(A.values()), b=bvec)
        return self._run_solver()

    def _linear_cost(
        self, nz: int, target: MotionTarget, db: np.ndarray, u_prev: np.ndarray, use_dir: bool
    ) -> np.ndarray:
        """The QP's linear cost: goal tracking, direction tracking (without an RCM), effort rate from the
        last command sent, and the depth slack's linear penalty."""
        s, N = self.s, self.N
        qvec = np.zeros(nz)
        g = np.asarray(target.position, float) * MM
        for k in range(1, N + 1):
            xo = (k - 1) * NX
            qvec[xo : xo + 3] = -2 * (s.w_position + (s.w_terminal if k == N else 0.0)) * g
            if use_dir:
                d_goal = target.direction if target.direction is not None else db[0]
                qvec[xo + 3 : xo + 6] = -2 * s.w_direction * np.asarray(d_goal, float)
        wd = np.array([s.w_dv] * 3 + [s.w_dw] * 2)
        qvec[NX * N : NX * N + NU] = -2 * wd * u_prev
        qvec[11 * N : 12 * N] = s.w_slack_linear
        return qvec

    def _build_solver(
        self, key: tuple, A: _Blocks, bvec: np.ndarray, qvec: np.ndarray, n_eq: int, n_in: int, nz: int
    ) -> None:
        """A new Clarabel solver for a new constraint structure (its sparsity pattern is cached)."""
        s = self.s
        rcm_on, line_on = key
        rows, cols, vals = A.arrays()
        pat = _Pattern(rows, cols, (n_eq + n_in, nz))
        P = self._cost(rcm_on, line_on)
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        settings.static_regularization_constant = s.static_regularization
        settings.max_iter = s.max_iter
        settings.iterative_refinement_enable = s.iterative_refinement
        settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = s.solver_tolerance
        if s.solve_time_limit_s is not None:
            settings.time_limit = s.solve_time_limit_s
        self._cones = [clarabel.ZeroConeT(n_eq), clarabel.NonnegativeConeT(n_in)]
        self._solver = clarabel.DefaultSolver(sp.triu(P).tocsc(), qvec, pat.csc(vals), bvec, self._cones, settings)
        self._pattern = pat
        self._key = key

    def _run_solver(self):
        """Solve; ``(z, info)`` with ``z`` None when the solve failed, was late or is not finite."""
        s = self.s
        # Timed here: Clarabel's ``solve_time`` also counts the setup of the solver's construction, so on a
        # solver built while the machine was busy every later solve would read as late.
        t0 = self.clock()
        sol = self._solver.solve()
        solve_time = self.clock() - t0
        status = str(sol.status)
        late = s.solve_time_limit_s is not None and solve_time > s.solve_time_limit_s
        info = (status + (" (late)" if late else ""), solve_time, int(sol.iterations))
        if status not in _OK or late:
            return None, info
        z = np.asarray(sol.x)
        if not np.all(np.isfinite(z)):
            return None, info
        return z, info
