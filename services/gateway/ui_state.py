"""What the UI shows: the ``{"type": "state", ...}`` object, built from a ``state_cache.Snapshot``.

Pure functions, JSON-ready output: NaN and infinity become null, numbers are rounded to what the
UI displays.  The same object is served by ``GET /api/state`` and pushed on ``/ws/state``.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from shared import messages as m
from shared import topics as tp

from .goals import click_hints

if TYPE_CHECKING:
    from .state_cache import ScanInfo, Snapshot


def _f(x: float | None, nd: int = 6) -> float | None:
    """A float for JSON: NaN/inf become null."""
    if x is None:
        return None
    x = float(x)
    return round(x, nd) if math.isfinite(x) else None


def _vec(a: Any, nd: int = 6) -> list[float | None] | None:
    if a is None:
        return None
    arr = np.asarray(a, float).ravel()
    if not np.isfinite(arr).any():
        return None
    return [_f(v, nd) for v in arr]


def services_view(
    alive: set[str], status: dict[str, tuple[float, m.ServiceStatus]], now: float, status_max_age_s: float, own: str
) -> dict[str, Any]:
    """Every known service: alive (liveliness token or fresh status; ``own`` always), pid, info."""
    names = sorted(set(tp.SERVICES) | alive | set(status))
    out: dict[str, Any] = {}
    for name in names:
        t_st = status.get(name)
        age = None if t_st is None else now - t_st[0]
        fresh = age is not None and age <= status_max_age_s
        st = t_st[1] if t_st else None
        out[name] = {
            "alive": name in alive or fresh or name == own,
            "liveliness": name in alive,
            "status_age_s": _f(age, 3),
            "pid": st.pid if st else None,
            "decode_errors": st.decode_errors if st else 0,
            "info": dict(st.info) if st else {},
        }
    return out


def _tool(det: tuple[float, m.ToolDetection] | None, now: float) -> dict[str, Any] | None:
    if det is None:
        return None
    t_d, d = det
    return {
        "visible": d.visible,
        "tip": _vec(d.tip_px, 2),
        "base": _vec(d.base_px, 2),
        "confidence": _f(d.confidence, 3),
        "estimated": d.tip_estimated,
        "frame_seq": d.frame_seq,
        "age_s": _f(now - t_d, 3),
        "model_version": d.model_version,
    }


def _scan(scan: ScanInfo | None, now: float) -> dict[str, Any] | None:
    if scan is None:
        return None
    g = scan.geometry
    return {
        "x0": _vec(g.x0_px, 2),
        "dx": _vec(g.dx_px, 2),
        "tracking": g.tracking,
        "stale": g.stale,
        "seq": scan.seq,
        "aline_spacing_m": g.aline_spacing_m,
        "depth_spacing_m": g.depth_spacing_m,
        "age_s": _f(now - scan.recv_time, 3),
    }


def _perception(perc: tuple[float, m.BScanPerception] | None, now: float) -> dict[str, Any] | None:
    if perc is None:
        return None
    t_p, p = perc
    valid = np.asarray(p.layer_valid, bool) if len(p.layer_valid) == len(p.ilm_row) else np.ones(len(p.ilm_row), bool)
    ilm = [(_f(v, 1) if ok else None) for v, ok in zip(np.asarray(p.ilm_row, float), valid)]
    rpe = [(_f(v, 1) if ok else None) for v, ok in zip(np.asarray(p.rpe_row, float), valid)]
    return {
        "bscan_seq": p.bscan_seq,
        "tool_visible": p.tool_visible,
        "tip": _vec(p.tip_px, 2),
        "base": _vec(p.base_px, 2),
        "confidence": _f(p.tool_confidence, 3),
        "ilm": ilm,
        "rpe": rpe,
        "aline_spacing_m": p.geometry.aline_spacing_m,
        "depth_spacing_m": p.geometry.depth_spacing_m,
        "model_version": p.model_version,
        "age_s": _f(now - t_p, 3),
    }


def _tip_to_goal_px(det: tuple[float, m.ToolDetection] | None, goal_px: Any) -> float | None:
    """Microscope px from the detected needle tip to the microscope goal (both in the detection's frame)."""
    if det is None or not det[1].visible:
        return None
    tip, goal = np.asarray(det[1].tip_px, float), np.asarray(goal_px, float)
    if tip.shape != (2,) or goal.shape != (2,) or not (np.isfinite(tip).all() and np.isfinite(goal).all()):
        return None
    return _f(float(np.hypot(*(goal - tip))), 1)


def _task(
    task: tuple[float, m.TaskState] | None, det: tuple[float, m.ToolDetection] | None, now: float
) -> dict[str, Any] | None:
    if task is None:
        return None
    t_t, k = task
    return {
        "state": k.state,
        "waiting_for": k.waiting_for,
        "message": k.message,
        "last_stop": k.last_stop,
        "microscope_goal": _vec(k.microscope_goal_px, 2),
        "bscan_goal": _vec(k.bscan_goal_px, 2),
        "tip_to_ilm_um": _f(k.tip_to_ilm_m * 1e6, 1),
        "tip_to_goal_um": _f(k.tip_to_goal_m * 1e6, 1),
        "tip_to_microscope_goal_px": _tip_to_goal_px(det, k.microscope_goal_px),
        "trial_id": k.trial_id,
        "durations_s": {a: _f(b, 2) for a, b in k.durations_s.items()},
        "age_s": _f(now - t_t, 3),
    }


def _robot(robot: tuple[float, m.RobotState] | None, now: float) -> dict[str, Any] | None:
    if robot is None:
        return None
    t_r, r = robot
    return {
        "q": _vec(r.q, 7),
        "tip_m": _vec(r.tip_m, 7),
        "needle_dir": _vec(r.needle_dir, 4),
        "speed_m_s": _f(float(np.linalg.norm(r.twist[:3])), 7),
        "operating_state": r.operating_state,
        "mode": r.mode,
        "estop": r.estop,
        "rcm_error_um": _f(r.rcm_error_m * 1e6, 2),
        "age_s": _f(now - t_r, 3),
    }


def _command(cmd: tuple[float, m.RobotCommand] | None, now: float) -> dict[str, Any] | None:
    if cmd is None:
        return None
    return {
        "mode": cmd[1].mode,
        "bscan_seq": cmd[1].bscan_seq,
        "supervised": cmd[1].supervised,
        "age_s": _f(now - cmd[0], 3),
    }


def _stop(stop: tuple[float, m.SupervisorStop] | None, current: bool, now: float) -> dict[str, Any] | None:
    if stop is None:
        return None
    s = stop[1]
    return {
        "code": s.code,
        "message": s.message,
        "latched": s.latched,
        "current": current,
        "age_s": _f(now - stop[0], 3),
    }


def _clicks(snap: Snapshot) -> dict[str, Any]:
    state = snap.task[1].state if snap.task is not None else None
    age = None if snap.perception is None else snap.t - snap.perception[0]
    return {view: hint.body() for view, hint in click_hints(state, age).items()}


def _calibration(cal: tuple[float, m.Calibration] | None) -> dict[str, Any] | None:
    if cal is None:
        return None
    c = cal[1]
    return {
        "status": c.status,
        "rms_residual_px": _f(c.rms_residual_px, 3),
        "max_residual_px": _f(c.max_residual_px, 3),
        "n_points": c.n_points,
        "rig_id": c.rig_id,
        "created_unix": _f(c.created_unix, 0),
        "message": c.message,
    }


#: Per trial, the metrics (in the record's order) and the characters of its failure the state carries:
#: a record at its bounds (256 metrics, 4096-character failure) would make every state update megabytes.
UI_TRIAL_METRICS = 24
UI_FAILURE_CHARS = 300


def _clip(text: str, n: int) -> str:
    return text if len(text) <= n else text[: n - 1] + "…"


def _trials(trials: list[tuple[float, m.TrialRecord]]) -> list[dict[str, Any]]:
    out = []
    for t, r in trials:
        metrics = list(r.metrics.items())
        out.append(
            {
                "trial_id": r.trial_id,
                "eye": r.eye,
                "success": r.success,
                "failure": _clip(r.failure, UI_FAILURE_CHARS),
                "metrics": {a: _f(b, 6) for a, b in metrics[:UI_TRIAL_METRICS]},
                "metrics_omitted": max(0, len(metrics) - UI_TRIAL_METRICS),
                "t": t,
            }
        )
    return out


def ui_state(snap: Snapshot, auth_required: bool) -> dict[str, Any]:
    """Overlays, workflow, robot, status: everything the operator view shows."""
    now = snap.t
    (mw, mh), (bw, bh) = snap.dims["microscope"], snap.dims["bscan"]
    return {
        "type": "state",
        "t": now,
        "auth_required": auth_required,
        "views": {
            "microscope": {"width": mw, "height": mh, "hz": _f(snap.rates["microscope"], 2)},
            "bscan": {"width": bw, "height": bh, "hz": _f(snap.rates["bscan"], 2)},
        },
        "tool": _tool(snap.detection, now),
        "scan": _scan(snap.scan, now),
        "perception": _perception(snap.perception, now),
        "task": _task(snap.task, snap.detection, now),
        "robot": _robot(snap.robot, now),
        "command": _command(snap.command, now),
        "stop": _stop(snap.stop, snap.stop_current, now),
        "clicks": _clicks(snap),
        "calibration": _calibration(snap.calibration),
        "services": snap.services,
        "models": snap.models,
        "trials": _trials(snap.trials),
        "events": snap.events,
    }
