"""The simulated pig eye: retinal geometry, eye motion, needle-tissue interaction and fundus textures.

Geometry (eye frame = robot frame axes, origin at the apex of the RPE sphere, which moves with the
eye): the top of the RPE band lies on a sphere of radius ``radius_m`` centred ``radius_m`` above the
apex, the ILM on a concentric sphere ``thickness(x, y)`` smaller, where the thickness map varies
smoothly (about 200 um).  The retinal layers between are fractions of that thickness.  Any ray can
be intersected with the layers analytically, which is how the OCT columns and the microscope's view
of the retina are computed, and how ground truth is produced.

Eye motion is a pure function of time (breathing oscillation plus a slow drift from sums of
sinusoids with seeded phases), so every process that knows the eye's name agrees on it.

Tissue interaction: before puncture the tip pushes the ILM down (the indentation equals the tip's
depth below the undeformed ILM); past the eye's puncture threshold the tip enters, the dimple relaxes
to a residual, and the tip is then inside the retina.  The state is integrated by the robot
simulator and carried in ``ToolTruth`` so every renderer shows the same thing.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from shared.twin.config import EyeMotionConfig, EyeParams, TwinConfig, load_eye_params

# Retinal interfaces as fractions of the ILM(0) -> RPE top(1) distance, with relative reflectivity (dB)
# of the layer that starts there: NFL, GCL, IPL, INL, OPL, ONL, ELM, IS, EZ (IS/OS), OS, IZ.
LAYERS: tuple[tuple[float, float], ...] = (
    (0.00, 28.0),  # nerve fibre layer
    (0.10, 16.0),  # ganglion cell layer
    (0.19, 21.0),  # inner plexiform layer
    (0.33, 8.0),  # inner nuclear layer
    (0.45, 18.0),  # outer plexiform layer
    (0.52, 3.0),  # outer nuclear layer
    (0.72, 13.0),  # external limiting membrane
    (0.74, 7.0),  # inner segments
    (0.82, 26.0),  # ellipsoid zone (IS/OS)
    (0.86, 13.0),  # outer segments
    (0.95, 21.0),  # interdigitation zone
)
RPE_BAND_M = 26e-6  # thickness of the bright RPE/Bruch band below the RPE top
VESSEL_DEPTH_FRAC = 0.14  # retinal vessels sit in the inner retina


@dataclass
class TissueState:
    indentation: float = 0.0  # m, depression of the ILM at the contact point
    punctured: bool = False
    contact_xy: tuple[float, float] = (0.0, 0.0)  # eye frame, m


class EyeGeometry:
    """Shape, placement and motion of one eye in the rig (no images: cheap to build)."""

    def __init__(self, params: EyeParams, cfg: TwinConfig) -> None:
        self.params = params
        self.cfg = cfg
        self.R = float(params.radius_m)
        rng = np.random.default_rng([31337, params.seed])
        # Thickness map: a few smooth cosine waves (wavelengths 4-14 mm).
        n = 5
        lam = rng.uniform(4e-3, 14e-3, n)
        ang = rng.uniform(0, 2 * np.pi, n)
        self._tk = np.stack([np.cos(ang), np.sin(ang)], 1) * (2 * np.pi / lam)[:, None]  # (n, 2) rad/m
        self._tph = rng.uniform(0, 2 * np.pi, n)
        w = rng.uniform(0.5, 1.0, n)
        self._tw = w / w.sum()
        # Motion.
        mc: EyeMotionConfig = cfg.eye_motion
        self.breath_amp = float(params.breathing_amp_m if params.breathing_amp_m is not None else mc.breathing_amp_m)
        self.breath_hz = float(
            params.breathing_hz if params.breathing_hz is not None else mc.breathing_hz * rng.uniform(0.85, 1.15)
        )
        drift = float(params.drift_amp_m if params.drift_amp_m is not None else mc.drift_amp_m)
        bdir = np.array([rng.normal(0, 0.25), rng.normal(0, 0.25), 1.0])
        self._bdir = bdir / np.linalg.norm(bdir)
        self._bph = rng.uniform(0, 2 * np.pi)
        self.heart_amp = float(mc.heartbeat_amp_m)
        self.heart_hz = float(mc.heartbeat_hz)
        self._hph = float(np.random.default_rng([31338, params.seed]).uniform(0, 2 * np.pi))  # own stream
        k = 3
        self._df = rng.uniform(mc.drift_hz_max / 8, mc.drift_hz_max, (3, k))
        self._dph = rng.uniform(0, 2 * np.pi, (3, k))
        amp = rng.uniform(0.5, 1.0, (3, k))
        amp /= amp.sum(axis=1, keepdims=True)
        self._damp = amp * (drift * np.array([1.0, 1.0, 0.25]))[:, None]
        # Placement: the ILM under the start tip is start_height below it.
        tip0 = cfg.start_tip()
        ax, ay = params.apex_offset_m
        rel = np.array([-ax, -ay])
        z_ilm = float(self.ilm_height(rel[0], rel[1]))
        self.origin0 = np.array([tip0[0] + ax, tip0[1] + ay, tip0[2] - cfg.start_height_m - z_ilm])

    # ---- shape ----
    def thickness(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        """ILM-to-RPE thickness (m) at eye-frame horizontal position."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        f = np.zeros(np.broadcast(x, y).shape)
        for (kx, ky), ph, w in zip(self._tk, self._tph, self._tw):
            f = f + w * np.cos(kx * x + ky * y + ph)
        return self.params.thickness_mean_m + self.params.thickness_var_m * f

    def ilm_height(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        """Height (m) of the undeformed ILM above the apex at eye-frame (x, y)."""
        th = self.thickness(x, y)
        r2 = np.asarray(x) ** 2 + np.asarray(y) ** 2
        return self.R - np.sqrt(np.maximum((self.R - th) ** 2 - r2, 1e-12))

    def rpe_height(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        r2 = np.asarray(x) ** 2 + np.asarray(y) ** 2
        return self.R - np.sqrt(np.maximum(self.R**2 - r2, 1e-12))

    # ---- motion ----
    def offset(self, t: float) -> np.ndarray:
        """Eye displacement (m, robot frame) at time t: breathing plus slow drift."""
        wave = self.breath_amp * np.sin(2 * np.pi * self.breath_hz * t + self._bph)
        if self.heart_amp:
            wave += self.heart_amp * np.sin(2 * np.pi * self.heart_hz * t + self._hph)
        d = (self._damp * np.sin(2 * np.pi * self._df * t + self._dph)).sum(axis=1)
        return wave * self._bdir + d

    def set_breathing(self, t: float, amp_m: float, hz: float) -> None:
        """Change the breathing from time ``t`` on (phase-continuous: no jump at ``t``)."""
        self._bph += 2 * np.pi * (self.breath_hz - hz) * t
        self.breath_amp, self.breath_hz = float(amp_m), float(hz)

    def origin(self, t: float) -> np.ndarray:
        return self.origin0 + self.offset(t)

    # ---- rays ----
    def _far_hit(self, rel: np.ndarray, b: np.ndarray, rho: np.ndarray | float) -> np.ndarray:
        """Far root of |rel + s b| = rho (rel: ray origins relative to the sphere centre)."""
        B = rel @ b
        C = np.einsum("ij,ij->i", rel, rel) - np.asarray(rho) ** 2
        disc = np.maximum(B * B - C, 0.0)
        return -B + np.sqrt(disc)

    def ray_layers(self, origins: np.ndarray, b: np.ndarray, origin_eye: np.ndarray) -> dict[str, np.ndarray]:
        """Path lengths from ``origins`` (n, 3) along unit ``b`` to the undeformed RPE top and ILM.

        Returns ``s_rpe``, ``s_ilm`` (m), ``xy`` (n, 2) eye-frame position of the ILM hit and
        ``thickness`` there.
        """
        centre = origin_eye + np.array([0.0, 0.0, self.R])
        rel = origins - centre
        s_rpe = self._far_hit(rel, b, self.R)
        p = rel + s_rpe[:, None] * b  # relative to centre
        th = self.thickness(p[:, 0], p[:, 1])
        s_ilm = self._far_hit(rel, b, self.R - th)
        p = rel + s_ilm[:, None] * b
        th = self.thickness(p[:, 0], p[:, 1])
        s_ilm = self._far_hit(rel, b, self.R - th)
        p = rel + s_ilm[:, None] * b
        return {"s_rpe": s_rpe, "s_ilm": s_ilm, "xy": p[:, :2].copy(), "thickness": th}

    # ---- tissue ----
    def dimple(self, xy: np.ndarray, tissue: TissueState) -> tuple[np.ndarray, np.ndarray]:
        """Downward displacement (m) of the ILM and of the RPE at eye-frame points ``xy`` (n, 2)."""
        if tissue.indentation <= 0.0:
            z = np.zeros(len(xy))
            return z, z
        d2 = ((xy - np.asarray(tissue.contact_xy)) ** 2).sum(axis=1)
        g = tissue.indentation * np.exp(-d2 / (2 * self.params.indent_sigma_m**2))
        return g, g * self.params.rpe_indent_ratio

    def tip_depth(self, tip: np.ndarray, t: float) -> tuple[float, np.ndarray, float]:
        """(depth of the tip below the undeformed ILM (m), tip eye-frame xy, local thickness)."""
        pe = tip - self.origin(t)
        h = float(self.ilm_height(pe[0], pe[1]))
        return h - float(pe[2]), pe[:2].copy(), float(self.thickness(pe[0], pe[1]))

    def step_tissue(self, state: TissueState, tip: np.ndarray, t: float) -> TissueState:
        """Quasi-static needle-tissue interaction: indentation, then puncture past the threshold."""
        pen, xy, _ = self.tip_depth(tip, t)
        thr = self.params.puncture_threshold_m
        if not state.punctured:
            if pen <= 0.0:
                return TissueState(0.0, False, (float(xy[0]), float(xy[1])))
            if pen < thr:
                return TissueState(pen, False, (float(xy[0]), float(xy[1])))
            return TissueState(self.params.residual_indent_frac * thr, True, (float(xy[0]), float(xy[1])))
        residual = self.params.residual_indent_frac * thr
        if pen - residual <= 0.0:  # withdrawn above the (relaxed) surface: out of the tissue
            return TissueState(max(pen, 0.0), False, (float(xy[0]), float(xy[1])))
        return TissueState(residual, True, state.contact_xy)


def make_eye_geometry(name_or_params: str | EyeParams, cfg: TwinConfig) -> EyeGeometry:
    params = load_eye_params(name_or_params) if isinstance(name_or_params, str) else name_or_params
    return EyeGeometry(params, cfg)


# ----------------------------------------------------------------------------------------------
# Fundus appearance
# ----------------------------------------------------------------------------------------------
TEX_PX_M = 12e-6  # texture pixel size (eye frame)
TEX_SIZE = 1600  # texture covers +-9.6 mm around the apex


def _smooth_noise(rng: np.random.Generator, size: int, sigma_px: float) -> np.ndarray:
    """Zero-mean, unit-std Gaussian-filtered noise, generated at low resolution when smooth."""
    f = max(1, int(sigma_px / 3))
    small = size // f + 2
    n: np.ndarray = rng.standard_normal((small, small)).astype(np.float32)
    s = sigma_px / f
    n = cv2.GaussianBlur(n, (0, 0), s, borderType=cv2.BORDER_REFLECT)
    if f > 1:
        n = cv2.resize(n, (small * f, small * f), interpolation=cv2.INTER_CUBIC)
    n = np.ascontiguousarray(n[:size, :size])
    n -= n.mean()
    n /= n.std() + 1e-9
    return n


def _vessel_tree(rng: np.random.Generator, params: EyeParams) -> list[tuple[np.ndarray, float]]:
    """Vessel polylines (eye-frame m) with widths (m), radiating from the optic disc."""
    a = np.deg2rad(params.disc_angle_deg)
    disc = params.disc_dist_m * np.array([np.cos(a), np.sin(a)])
    lim = TEX_SIZE * TEX_PX_M / 2 * 1.05
    out: list[tuple[np.ndarray, float]] = []
    stack: list[tuple[np.ndarray, float, float, int]] = []
    for k in range(params.n_vessel_trunks):
        heading = 2 * np.pi * k / params.n_vessel_trunks + rng.normal(0, 0.25)
        start = disc + params.disc_radius_m * 0.3 * np.array([np.cos(heading), np.sin(heading)])
        stack.append((start, heading, rng.uniform(100e-6, 150e-6), 0))
    step = 80e-6
    while stack and len(out) < 160:
        p, h, w, depth = stack.pop()
        pts = [p.copy()]
        curv = rng.normal(0, 0.004)
        for _ in range(400):
            radial = np.arctan2(p[1] - disc[1], p[0] - disc[0])
            pull = np.angle(np.exp(1j * (radial - h)))  # vessels keep running away from the disc
            curv = 0.95 * curv + rng.normal(0, 0.0035) + 0.004 * pull
            h += curv
            p = p + step * np.array([np.cos(h), np.sin(h)])
            pts.append(p.copy())
            w *= 0.9975
            if np.any(np.abs(p) > lim) or w < 14e-6:
                break
            if depth < 4 and rng.random() < 0.018 and len(pts) > 8:
                side = rng.choice([-1.0, 1.0])
                cw = w * rng.uniform(0.45, 0.7)
                stack.append((p.copy(), h + side * rng.uniform(0.5, 0.9), cw, depth + 1))
                w *= 0.93
        out.append((np.array(pts), w))
    return out


@dataclass
class EyeTextures:
    rgb: np.ndarray  # (TEX_SIZE, TEX_SIZE, 3) uint8, row = y, col = x (eye frame)
    vessel: np.ndarray  # (TEX_SIZE, TEX_SIZE) float32 in [0, 1]
    px_m: float = TEX_PX_M

    @property
    def rgba(self) -> np.ndarray:
        """The colour texture with a fourth channel (OpenCV's remap is much faster on 4 channels)."""
        if getattr(self, "_rgba", None) is None:
            self._rgba = cv2.cvtColor(self.rgb, cv2.COLOR_RGB2RGBA)
        return self._rgba

    def to_tex(self, xy: np.ndarray) -> np.ndarray:
        """Eye-frame metres (..., 2) -> texture (col, row) pixel coordinates."""
        return xy / self.px_m + (TEX_SIZE - 1) / 2.0

    def vessel_at(self, xy: np.ndarray) -> np.ndarray:
        c = np.clip(np.rint(self.to_tex(xy)).astype(np.int64), 0, TEX_SIZE - 1)
        return self.vessel[c[:, 1], c[:, 0]]


_TEXTURES: dict[tuple, EyeTextures] = {}


def eye_textures(params: EyeParams) -> EyeTextures:
    """Fundus colour texture and vessel map of an eye (built once per process, ~0.5 s)."""
    key = (params.name, params.seed, tuple(params.base_rgb), tuple(params.vessel_rgb), params.disc_dist_m)
    tex = _TEXTURES.get(key)
    if tex is None:
        if len(_TEXTURES) >= 12:
            _TEXTURES.pop(next(iter(_TEXTURES)))
        tex = _TEXTURES[key] = build_textures(params)
    return tex


def build_textures(params: EyeParams) -> EyeTextures:
    rng = np.random.default_rng([4242, params.seed])
    S = TEX_SIZE
    low = _smooth_noise(rng, S, 90.0)
    mid = _smooth_noise(rng, S, 14.0)
    fine = _smooth_noise(rng, S, 1.6)
    mottle = _smooth_noise(rng, S, 5.0)
    base = np.asarray(params.base_rgb, np.float32)
    lum = 1.0 + 0.10 * low + 0.045 * mid + 0.03 * fine + 0.04 * np.maximum(mottle, 0)
    # Redder where darker, yellower where brighter (pigment density).
    img = np.empty((S, S, 3), np.float32)
    img[..., 0] = base[0] * lum
    img[..., 1] = base[1] * (lum + 0.06 * low + 0.03 * mid)
    img[..., 2] = base[2] * (lum + 0.04 * low)
    # Optic disc (pale, with a cup) and the peripapillary ring.
    a = np.deg2rad(params.disc_angle_deg)
    disc = params.disc_dist_m * np.array([np.cos(a), np.sin(a)])
    yy, xx = np.mgrid[0:S, 0:S].astype(np.float32)
    dc = disc / TEX_PX_M + (S - 1) / 2.0
    rd = np.sqrt((xx - dc[0]) ** 2 + (yy - dc[1]) ** 2) * TEX_PX_M / params.disc_radius_m
    disc_w = np.clip(1.4 - rd, 0.0, 1.0) ** 0.7
    disc_w = cv2.GaussianBlur(disc_w, (0, 0), 3.0)
    cup = np.clip(1.0 - rd / 0.45, 0, 1)
    disc_rgb = np.array([238.0, 214.0, 170.0], np.float32)
    for c in range(3):
        img[..., c] = img[..., c] * (1 - disc_w) + disc_rgb[c] * (1 + 0.06 * mid) * disc_w + 12 * cup
    # Nerve fibre striations radiating from the disc (subtle brightening).
    theta = np.arctan2(yy - dc[1], xx - dc[0])
    stri = np.sin(theta * 180.0 + 2.0 * mid) * np.exp(-np.maximum(rd - 1, 0) / 6.0)
    img *= (1.0 + 0.025 * stri)[..., None]
    del xx, yy, theta, stri, rd
    # Vessels.
    vmask = np.zeros((S, S), np.uint8)
    reflex = np.zeros((S, S), np.uint8)
    for pts, w in _vessel_tree(rng, params):
        tp = pts / TEX_PX_M + (S - 1) / 2.0
        wpx = max(1, int(round(w / TEX_PX_M)))
        val = int(np.clip(140 + 115 * min(1.0, w / 60e-6), 0, 255))
        cv2.polylines(vmask, [np.round(tp * 4).astype(np.int32)], False, val, wpx, cv2.LINE_AA, shift=2)
        if wpx >= 4:
            cv2.polylines(
                reflex, [np.round(tp * 4).astype(np.int32)], False, 200, max(1, wpx // 4), cv2.LINE_AA, shift=2
            )
    v = cv2.GaussianBlur(vmask.astype(np.float32) / 255.0, (0, 0), 0.8)
    r = cv2.GaussianBlur(reflex.astype(np.float32) / 255.0, (0, 0), 0.8)
    vcol = np.asarray(params.vessel_rgb, np.float32)
    for c in range(3):
        img[..., c] = img[..., c] * (1 - 0.85 * v) + vcol[c] * (1 + 0.05 * mid) * 0.85 * v
    img += (r * 35.0)[..., None]
    return EyeTextures(rgb=np.clip(img, 0, 255).astype(np.uint8), vessel=v.astype(np.float32))
