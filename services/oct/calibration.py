"""Galvo calibration X = R V + T: the paper's least-squares fit, its acceptance checks, and its file.

``X`` is the laser aiming spot in the microscope image (px, [u, v]) and ``V`` the two galvo
voltages.  ``fit_affine`` is the closed form of the paper (Microscope-OCT Calibration, eqs. 3-6):
with centred data  𝕍 = [V_i - V̄],  𝕏 = [X_i - X̄],

    Rᵀ = (𝕍 𝕍ᵀ)⁻¹ 𝕍 𝕏ᵀ,      T = X̄ - R V̄.

``calibrate`` adds what a lab needs before trusting it: per-point and total residuals, a refusal
when the voltage grid is degenerate, when R is near singular (a galvo that does not move, a spot
detector locked on a fixed reflection) or when residuals exceed a threshold, each refusal saying
what to check.  ``GalvoCalibration`` is the accepted result, saved as JSON with rig id, creation
time and residuals; ``assess`` says whether a loaded one is usable now (ok/stale/missing/invalid).
A file that is not UTF-8 JSON, holds NaN or infinity anywhere, or whose R, T are absurd is "invalid",
never an exception: the OCT service reloads the file while it runs.

Everything here is plain numpy with no I/O except ``save``/``load``.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, cast

import numpy as np

FILE_FORMAT = "eyesurg-galvo-calibration"
FILE_VERSION = 1
MAX_FILE_BYTES = 4 * 1024 * 1024
# Bounds on |R| (Frobenius, px per volt) and |T| (px) of any real microscope and galvo pair; outside
# them a file is corrupt or hand-made, and R⁻¹ would turn a pixel into absurd voltages.
MIN_R_NORM = 1e-2
MAX_R_NORM = 1e6
MAX_T_PX = 1e6


class CalibrationError(ValueError):
    """A fit that must not be used; the message says what is wrong and what to check."""


@dataclass(frozen=True)
class FitLimits:
    """Acceptance thresholds for a galvo calibration."""

    max_condition: float = 1e3  # of R (singular-value ratio)
    max_grid_condition: float = 1e4  # of the centred voltage grid 𝕍𝕍ᵀ
    max_rms_px: float = 1.5
    max_point_px: float = 4.0
    min_points: int = 6


def fit_affine(V: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares R (2x2), T (2,) of X = R V + T; ``V`` and ``X`` are (N, 2).

    Raises ``CalibrationError`` when 𝕍𝕍ᵀ cannot be inverted (all voltages on one line).
    """
    V = np.asarray(V, dtype=float)
    X = np.asarray(X, dtype=float)
    if V.ndim != 2 or V.shape[1] != 2 or X.shape != V.shape:
        raise CalibrationError(f"expected matching (N, 2) voltages and positions, got {V.shape} and {X.shape}")
    if not (np.isfinite(V).all() and np.isfinite(X).all()):
        raise CalibrationError("voltages and spot positions must be finite")
    v_bar = V.mean(axis=0)
    x_bar = X.mean(axis=0)
    VV = (V - v_bar).T  # 𝕍, 2 x N
    XX = (X - x_bar).T  # 𝕏, 2 x N
    G = VV @ VV.T
    if np.linalg.matrix_rank(G) < 2:
        raise CalibrationError("the voltage grid spans less than two dimensions: 𝕍𝕍ᵀ is singular")
    Rt = np.linalg.solve(G, VV @ XX.T)  # (𝕍𝕍ᵀ)⁻¹ 𝕍 𝕏ᵀ
    R = Rt.T
    T = x_bar - R @ v_bar
    return R, T


def residuals_px(R: np.ndarray, T: np.ndarray, V: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Euclidean residual |R V_i + T - X_i| (px) of each point."""
    V = np.asarray(V, dtype=float)
    X = np.asarray(X, dtype=float)
    return np.linalg.norm(V @ np.asarray(R).T + np.asarray(T) - X, axis=1)


def condition(R: np.ndarray) -> float:
    s = np.linalg.svd(np.asarray(R, dtype=float), compute_uv=False)
    return math.inf if s[-1] <= 0.0 else float(s[0] / s[-1])


@dataclass
class GalvoCalibration:
    """An accepted calibration and the data it was fitted to."""

    R: np.ndarray
    T: np.ndarray
    rig_id: str
    created_unix: float
    voltages: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (N, 2) V
    points_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (N, 2) detected spots
    residuals_px: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (N,)
    notes: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.R = np.asarray(self.R, dtype=float).reshape(2, 2)
        self.T = np.asarray(self.T, dtype=float).reshape(2)
        self.voltages = np.asarray(self.voltages, dtype=float).reshape(-1, 2)
        self.points_px = np.asarray(self.points_px, dtype=float).reshape(-1, 2)
        self.residuals_px = np.asarray(self.residuals_px, dtype=float).reshape(-1)
        self._R_inv = np.linalg.inv(self.R)

    @property
    def rms_px(self) -> float:
        r = self.residuals_px
        return float(np.sqrt(np.mean(r**2))) if r.size else 0.0

    @property
    def max_px(self) -> float:
        return float(self.residuals_px.max()) if self.residuals_px.size else 0.0

    @property
    def R_inv(self) -> np.ndarray:
        return self._R_inv

    def pixel_for(self, v: np.ndarray) -> np.ndarray:
        """X = R V + T: image position (px) of the beam at voltages ``v``."""
        return self.R @ np.asarray(v, dtype=float) + self.T

    def voltage_for(self, x_px: np.ndarray) -> np.ndarray:
        """V = R⁻¹ (X - T): voltages that put the beam at image position ``x_px``."""
        return self._R_inv @ (np.asarray(x_px, dtype=float) - self.T)

    @property
    def magnification(self) -> float | None:
        """The zoom the camera reported while the calibration was made (None: not reported)."""
        mag = self.notes.get("magnification")
        return float(mag) if isinstance(mag, (int, float)) and mag > 0 else None

    def zoomed(self, r: float, centre_px: np.ndarray) -> GalvoCalibration:
        """The calibration of the image zoomed by ``r`` about ``centre_px``: R' = r R, T' = c + r (T - c)."""
        c = np.asarray(centre_px, float)
        return replace(self, R=r * self.R, T=c + r * (self.T - c))

    def delta_voltage_for(self, dx_px: np.ndarray) -> np.ndarray:
        """ΔV = R⁻¹ ΔX: the voltage tangent of an image-plane tangent."""
        return self._R_inv @ np.asarray(dx_px, dtype=float)

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FILE_FORMAT,
            "version": FILE_VERSION,
            "rig_id": self.rig_id,
            "created_unix": float(self.created_unix),
            "R": self.R.tolist(),
            "T": self.T.tolist(),
            "rms_residual_px": self.rms_px,
            "max_residual_px": self.max_px,
            "n_points": int(self.residuals_px.size),
            "points": [
                {"v": v.tolist(), "x_px": x.tolist(), "residual_px": float(r)}
                for v, x, r in zip(self.voltages, self.points_px, self.residuals_px)
            ],
            "notes": self.notes,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> GalvoCalibration:
        if not isinstance(d, dict) or d.get("format") != FILE_FORMAT:
            raise CalibrationError("not a galvo calibration file")
        if d.get("version") != FILE_VERSION:
            raise CalibrationError(f"calibration file version {d.get('version')!r}, this build reads {FILE_VERSION}")
        try:
            pts = d.get("points", [])
            cal = cls(
                R=np.array(d["R"], dtype=float),
                T=np.array(d["T"], dtype=float),
                rig_id=str(d["rig_id"]),
                created_unix=float(d["created_unix"]),
                voltages=np.array([p["v"] for p in pts], dtype=float).reshape(-1, 2),
                points_px=np.array([p["x_px"] for p in pts], dtype=float).reshape(-1, 2),
                residuals_px=np.array([p["residual_px"] for p in pts], dtype=float),
                notes=dict(d.get("notes", {})),
            )
        except (KeyError, TypeError, ValueError, OverflowError, np.linalg.LinAlgError) as exc:
            raise CalibrationError(f"malformed calibration file: {exc}") from None
        cal.check()
        return cal

    def check(self) -> None:
        """Raise ``CalibrationError`` unless every number is finite and R, T are physically plausible."""
        if not (np.isfinite(self.R).all() and np.isfinite(self.T).all()):
            raise CalibrationError("calibration R or T is not finite")
        norm = float(np.linalg.norm(self.R))
        if not MIN_R_NORM <= norm <= MAX_R_NORM:
            raise CalibrationError(
                f"calibration R has norm {norm:.3g} px/V, outside [{MIN_R_NORM:g}, "
                f"{MAX_R_NORM:g}]: not a galvo calibration"
            )
        if float(np.abs(self.T).max()) > MAX_T_PX:
            raise CalibrationError(f"calibration T = {self.T.tolist()} px is absurd (limit {MAX_T_PX:g} px)")
        if not np.isfinite(self._R_inv).all():
            raise CalibrationError("calibration R cannot be inverted")
        if not math.isfinite(self.created_unix):
            raise CalibrationError(f"calibration creation time {self.created_unix} is not a time")
        for name, a in (
            ("voltages", self.voltages),
            ("spot positions", self.points_px),
            ("residuals", self.residuals_px),
        ):
            if not np.isfinite(a).all():
                raise CalibrationError(f"calibration {name} contain NaN or infinity")
        if (self.residuals_px < 0).any():
            raise CalibrationError("calibration residuals must not be negative")

    def save(self, path: str | Path) -> Path:
        """Write atomically (a crash never leaves half a file); refuse what ``load`` would refuse."""
        self.check()
        try:
            text = json.dumps(self.to_dict(), indent=2, allow_nan=False)
        except (TypeError, ValueError) as exc:  # notes holding NaN or objects JSON cannot hold
            raise CalibrationError(f"calibration cannot be saved: {exc}") from None
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=p.name, dir=p.parent)
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                f.write(text)
            os.replace(tmp, p)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return p

    @classmethod
    def load(cls, path: str | Path) -> GalvoCalibration:
        p = Path(path)
        raw = p.read_bytes()
        if len(raw) > MAX_FILE_BYTES:
            raise CalibrationError(f"{p} is {len(raw)} bytes, more than a calibration file ({MAX_FILE_BYTES})")
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise CalibrationError(f"{p} is not UTF-8 text (byte {exc.start}): not a calibration file") from None
        try:
            data = json.loads(text, parse_constant=_refuse_constant)
        except (json.JSONDecodeError, CalibrationError) as exc:
            raise CalibrationError(f"{p} is not valid JSON: {exc}") from None
        except RecursionError:
            raise CalibrationError(f"{p} is not valid JSON: nested too deeply") from None
        return cls.from_dict(data)


def _refuse_constant(name: str) -> float:
    raise CalibrationError(f"{name} is not a number a calibration may hold")


def calibrate(
    V: np.ndarray,
    X: np.ndarray,
    rig_id: str,
    created_unix: float,
    limits: FitLimits = FitLimits(),
) -> GalvoCalibration:
    """Fit, check and return an accepted calibration, or raise ``CalibrationError`` saying why not."""
    V = np.asarray(V, dtype=float).reshape(-1, 2)
    X = np.asarray(X, dtype=float).reshape(-1, 2)
    n = V.shape[0]
    if n < limits.min_points:
        raise CalibrationError(
            f"only {n} spot positions (need {limits.min_points}): check that the laser viewing card is in the "
            "field, the aiming beam is on, and the voltage grid stays inside the camera's view"
        )
    G = np.cov(V.T, bias=True)
    grid_cond = condition(G)
    if grid_cond > limits.max_grid_condition:
        raise CalibrationError(
            f"the voltage grid is degenerate (condition number {grid_cond:.3g} > {limits.max_grid_condition:.3g}): "
            "use a grid that varies both galvo voltages"
        )
    R, T = fit_affine(V, X)
    cond = condition(R)
    if cond > limits.max_condition:
        raise CalibrationError(
            f"R is near singular (condition number {cond:.3g} > {limits.max_condition:.3g}; "
            f"R = {np.array2string(R, precision=3)}): the spot barely moves along one direction. Check that both "
            "galvos are powered and wired to the right channels, that the spot detector is not locked on a fixed "
            "reflection, and that the voltage grid is large enough"
        )
    res = residuals_px(R, T, V, X)
    rms = float(np.sqrt(np.mean(res**2)))
    worst = int(np.argmax(res))
    if rms > limits.max_rms_px or res[worst] > limits.max_point_px:
        bad = np.flatnonzero(res > limits.max_point_px)
        listing = ", ".join(f"V={np.round(V[i], 3).tolist()} ({res[i]:.2f} px)" for i in bad[:5]) or "none"
        raise CalibrationError(
            f"residuals too large (rms {rms:.2f} px, limit {limits.max_rms_px}; max {res[worst]:.2f} px at point "
            f"{worst}, limit {limits.max_point_px}; points over the limit: {listing}). Check the spot detection "
            "(viewing card in focus, no other bright spot, exposure not saturated), galvo settling time before "
            "each image, and that the grid stays within the galvos' linear range"
        )
    return GalvoCalibration(
        R=R,
        T=T,
        rig_id=rig_id,
        created_unix=created_unix,
        voltages=V,
        points_px=X,
        residuals_px=res,
        notes={"condition": cond, "grid_condition": grid_cond},
    )


@dataclass(frozen=True)
class Assessment:
    status: str  # "ok", "missing", "stale", "invalid"
    message: str
    calibration: GalvoCalibration | None = None

    @property
    def usable(self) -> bool:
        return self.status == "ok"


def assess(
    cal: GalvoCalibration | None, rig_id: str, now_unix: float, max_age_s: float, limits: FitLimits = FitLimits()
) -> Assessment:
    """Whether ``cal`` may drive tool tracking now on ``rig_id``."""
    if cal is None:
        return Assessment("missing", "no galvo calibration: run `eyesurg calibrate galvo`")
    try:
        cal.check()
    except CalibrationError as exc:
        return Assessment("invalid", str(exc), cal)
    if cal.rig_id != rig_id:
        return Assessment("stale", f"calibration is for rig {cal.rig_id!r}, this is rig {rig_id!r}: recalibrate", cal)
    age = now_unix - cal.created_unix
    if age > max_age_s:
        return Assessment(
            "stale", f"calibration is {age / 3600.0:.1f} h old (limit {max_age_s / 3600.0:.1f} h): recalibrate", cal
        )
    if age < -60.0:
        return Assessment("invalid", "calibration was created in the future: check this host's clock", cal)
    cond = condition(cal.R)
    if cond > limits.max_condition:
        return Assessment("invalid", f"calibration R is near singular (condition number {cond:.3g})", cal)
    return Assessment(
        "ok", f"calibrated {age / 60.0:.0f} min ago, rms {cal.rms_px:.2f} px over {cal.residuals_px.size} points", cal
    )


def load_and_assess(
    path: str | Path, rig_id: str, now_unix: float, max_age_s: float, limits: FitLimits = FitLimits()
) -> Assessment:
    p = Path(path)
    if not p.is_file():
        return Assessment("missing", f"no galvo calibration at {p}: run `eyesurg calibrate galvo`")
    try:
        cal = GalvoCalibration.load(p)
    except (CalibrationError, OSError, np.linalg.LinAlgError) as exc:
        return Assessment("invalid", f"cannot use {p}: {exc}")
    except Exception as exc:  # a file must never stop the service: anything unforeseen is "invalid" too
        return Assessment("invalid", f"cannot use {p}: {type(exc).__name__}: {exc}")
    return assess(cal, rig_id, now_unix, max_age_s, limits)


def voltage_grid(v_min: np.ndarray, v_max: np.ndarray, n: int = 5, margin: float = 0.1) -> np.ndarray:
    """An n x n grid of voltage pairs inside [v_min, v_max], ``margin`` (fraction) from the edges."""
    v_min = np.asarray(v_min, dtype=float)
    v_max = np.asarray(v_max, dtype=float)
    span = v_max - v_min
    lo, hi = v_min + margin * span, v_max - margin * span
    a = np.linspace(lo[0], hi[0], n)
    b = np.linspace(lo[1], hi[1], n)
    return np.array([[x, y] for y in b for x in a])


@dataclass(frozen=True)
class Spot:
    x_px: np.ndarray  # (2,) [u, v], sub-pixel
    prominence: float  # peak response over the image's robust noise level
    peak: float
    clipped: bool = False  # the spot's region touches the image edge: its centroid is pulled inward


def find_spot(
    image: np.ndarray,
    *,
    background: np.ndarray | None = None,
    sigma_px: float = 1.5,
    min_prominence: float = 10.0,
    max_radius_px: int = 25,
) -> Spot | None:
    """The laser aiming spot: the strongest compact blob that differs from the background, to sub-pixel precision.

    The image's deviation from ``background`` (the same scene without the spot; without one, a
    wide box-filtered copy of the image) is taken as a colour-difference magnitude, so a spot of any
    colour on a card of any colour shows, saturated or not.  The peak of its lightly smoothed
    version must stand ``min_prominence`` robust standard deviations (MAD) above the rest of the
    image, otherwise None (no spot, or only noise).  The position is the weighted centroid of the
    connected region above half the peak around it, which stays centred on a saturated,
    flat-topped spot.  A region that touches the image edge is cut off there, so its centroid lies
    inside the true centre; such a spot is returned with ``clipped`` set, and a fit leaves it out.
    """
    import cv2

    img = np.asarray(image, dtype=np.float32)
    if img.ndim == 2:
        img = img[..., None]
    bg: np.ndarray
    if background is not None:
        bg = np.asarray(background, dtype=np.float32).reshape(img.shape)
    else:
        k = 4 * int(max_radius_px) + 1  # a box filter costs the same at any size
        bg = cv2.blur(img, (k, k), borderType=cv2.BORDER_REFLECT).reshape(img.shape)
    diff = img - bg
    mag = np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))
    sm = cv2.GaussianBlur(mag, (0, 0), sigma_px)
    v, u = cast(tuple[int, int], np.unravel_index(int(np.argmax(sm)), sm.shape))  # np.intp indices
    peak = float(sm[v, u])
    med = float(np.median(sm))
    mad = float(np.median(np.abs(sm - med))) * 1.4826 + 1e-6
    prominence = (peak - med) / mad
    if prominence < min_prominence:
        return None
    r = int(max_radius_px)
    v0, v1 = max(v - r, 0), min(v + r + 1, sm.shape[0])
    u0, u1 = max(u - r, 0), min(u + r + 1, sm.shape[1])
    win = sm[v0:v1, u0:u1]
    half = med + 0.5 * (peak - med)
    mask = (win > half).astype(np.uint8)
    _, labels = cv2.connectedComponents(mask, connectivity=8)
    region = labels == labels[v - v0, u - u0]
    w = np.where(region, win - half, 0.0)
    vv, uu = np.mgrid[v0:v1, u0:u1]
    h_img, w_img = sm.shape
    rows, cols = vv[region], uu[region]
    clipped = bool(rows.min() == 0 or cols.min() == 0 or rows.max() == h_img - 1 or cols.max() == w_img - 1)
    tot = float(w.sum())
    if tot <= 0:
        return Spot(np.array([float(u), float(v)]), prominence, peak, clipped)
    return Spot(np.array([float((w * uu).sum() / tot), float((w * vv).sum() / tot)]), prominence, peak, clipped)
