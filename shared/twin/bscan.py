"""OCT B-scan formation: per-A-line geometry (retinal layers, needle, vessels) and the image.

Column ``c`` of an ``n``-A-line B-scan is the beam at ``V = v0 + t dv`` with ``t = -1 + (2c + 1)/n``
(plus the galvo's settling transient after flyback); row ``r`` is ``r * depth_spacing`` below the
zero-delay plane, along the beam.  For each A-line the ray is intersected analytically with the
(indented) ILM and RPE spheres and with the needle.  The image is then formed in dB:

* tissue reflectivity from a lookup table indexed by the position between ILM and RPE (so every
  layer follows curvature, thickness changes and indentation), with a second table row for A-lines
  under a retinal vessel (bright lumen, shadow beneath);
* fully developed speckle and the depth fall-off from a precomputed table, the noise floor from
  another, both sampled at random offsets;
* everything below the needle's entry point is shadowed (the silver coating blocks the beam), and
  the coating's reflection is drawn as a bright, saturating band with its own speckle;
* conversion to 8 bits over a fixed dB window.

``BScanGeometry`` is also what ground truth is computed from, so labels and images always agree.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import cast

import cv2
import numpy as np

from shared.twin.eye import LAYERS, RPE_BAND_M, VESSEL_DEPTH_FRAC, TissueState
from shared.twin.tool import ToolTruth

W0 = 32  # LUT entries for the vitreous
N_RET = 256  # LUT entries between ILM and RPE top
N_BELOW = 480  # LUT entries (one per row) below the RPE top
N_END = 8  # shadow floor
LUT_LEN = W0 + N_RET + N_BELOW + N_END
DB_LO = -3.0  # display window (dB re. noise floor)
DB_HI = 37.0
_TABLE_W = 3072


@dataclass
class BScanAppearance:
    """Knobs for domain randomization; the defaults are the rig's look."""

    gain_db: float = 0.0  # tissue signal vs noise floor
    noise_db: float = 0.0  # noise floor raise (>= 0)
    contrast: float = 1.0  # display window scale
    layer_jitter_db: list[float] = field(default_factory=lambda: [0.0] * len(LAYERS))
    rpe_db: float = 0.0
    choroid_db: float = 0.0
    axial_blur_px: float = 1.1
    needle_db: float = 0.0
    falloff_scale: float = 1.0
    vitreous_db: float = -14.0  # faint vitreous haze


@dataclass
class BScanGeometry:
    n: int
    t_mid: float
    origins: np.ndarray  # (n, 3) zero-delay points of the A-lines (robot frame)
    beam: np.ndarray  # (3,) beam direction
    ab: np.ndarray  # (n, 2) focal-plane beam positions
    ilm_row: np.ndarray  # (n,) float rows of the (indented) ILM
    rpe_row: np.ndarray  # (n,) float rows of the RPE top
    xy: np.ndarray  # (n, 2) eye-frame positions of the ILM hits
    vessel: np.ndarray  # (n,) vessel strength in [0, 1]
    needle_row: np.ndarray  # (n,) row where the beam enters the needle (inf: no hit)
    needle_cos: np.ndarray  # (n,) cosine of incidence on the needle surface
    card: bool = False  # laser viewing card in the beam instead of the eye


def _speckle_db(
    rng: np.random.Generator, shape: tuple[int, int], s_row: float, s_col: float, looks: int = 2
) -> np.ndarray:
    """Speckle intensity in dB (mean intensity 1) averaged over ``looks`` independent patterns."""
    inten = np.zeros(shape, np.float32)
    for _ in range(looks):
        re = cv2.GaussianBlur(rng.standard_normal(shape).astype(np.float32), (0, 0), sigmaX=s_col, sigmaY=s_row)
        im = cv2.GaussianBlur(rng.standard_normal(shape).astype(np.float32), (0, 0), sigmaX=s_col, sigmaY=s_row)
        inten += re * re + im * im
    inten /= inten.mean()
    return (10.0 * np.log10(np.maximum(inten, 1e-3))).astype(np.float32)


_TABLES: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}


def speckle_tables(n_depth: int, falloff: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(speckle + fall-off, noise floor) dB tables of (n_depth, 3072): shared by all renderers."""
    key = (n_depth, falloff.tobytes())
    if key not in _TABLES:
        rng = np.random.default_rng(99)
        sp = _speckle_db(rng, (n_depth, _TABLE_W), 1.1, 0.9) + falloff[:, None].astype(np.float32)
        nz = _speckle_db(rng, (n_depth, _TABLE_W), 0.6, 0.5, looks=1)
        nz = np.maximum(nz, DB_LO + 0.01).astype(np.float32)
        _TABLES[key] = (np.ascontiguousarray(sp), np.ascontiguousarray(nz))
    return _TABLES[key]


LUT_UP = 4  # LUT entries per index unit (nearest lookup on a 4x finer table ~ linear interpolation)
N_VESSEL = 4  # vessel strength levels


def build_lut(eye_params, app: BScanAppearance) -> np.ndarray:
    """(N_VESSEL, LUT_LEN * LUT_UP) float32 reflectivity table in dB, one row per vessel strength level.

    Index unit ``i`` (before the x4 refinement): ``i < W0`` vitreous, ``W0 <= i < W0 + N_RET`` the retina
    from ILM to RPE top, then one unit per row below the RPE top (RPE band, choroid, sclera), then floor.
    """
    lut = np.full((2, LUT_LEN), -40.0, np.float32)
    g = app.gain_db + eye_params.layer_gain_db
    lut[:, :W0] = app.vitreous_db
    u = (np.arange(N_RET) + 0.5) / N_RET
    bounds = np.array([b for b, _ in LAYERS] + [1.0])
    vals = np.array([v for _, v in LAYERS]) + np.asarray(app.layer_jitter_db, float)
    idx = np.clip(np.searchsorted(bounds, u, side="right") - 1, 0, len(LAYERS) - 1)
    ret = vals[idx] + g - 3.0 * u  # attenuation through the retina
    lut[:, W0 : W0 + N_RET] = ret
    d = np.arange(N_BELOW) * 2.6  # um below the RPE top
    rpe_um = RPE_BAND_M * 1e6
    below = np.select(
        [d < rpe_um, d < rpe_um + 12, d < 260],
        [32.0 + eye_params.rpe_gain_db + app.rpe_db, 17.0, 12.0 + app.choroid_db - 0.04 * (d - rpe_um - 12)],
        4.0 + app.choroid_db - 0.05 * (d - 260),
    )
    lut[:, W0 + N_RET : W0 + N_RET + N_BELOW] = np.maximum(below + g, -40.0)
    # Vessel row: bright lumen wall, then a shadow.
    v0 = W0 + int(VESSEL_DEPTH_FRAC * N_RET)
    v1 = v0 + int(0.07 * N_RET)
    lut[1, v0 : v0 + 6] += 6.0
    lut[1, v0 + 6 : v1] = 14.0 + g
    lut[1, v1 : W0 + N_RET + N_BELOW] -= 11.0
    # Axial blur: in the retina one row spans ~N_RET / 77 units, below the RPE one row is one unit.
    s_ret = app.axial_blur_px * N_RET / 77.0
    for k in range(2):
        a = cv2.GaussianBlur(
            lut[k : k + 1, : W0 + N_RET + 4].copy(), (0, 0), sigmaX=s_ret, sigmaY=0.1, borderType=cv2.BORDER_REPLICATE
        )
        b = cv2.GaussianBlur(
            lut[k : k + 1, W0 + N_RET - 4 :].copy(),
            (0, 0),
            sigmaX=app.axial_blur_px,
            sigmaY=0.1,
            borderType=cv2.BORDER_REPLICATE,
        )
        lut[k, W0 : W0 + N_RET] = a[0, W0 : W0 + N_RET]
        lut[k, W0 + N_RET :] = b[0, 4:]
    lut[:, -N_END:] = -40.0
    x = (np.arange(LUT_LEN * LUT_UP) + 0.5) / LUT_UP - 0.5
    fine = np.stack([np.interp(x, np.arange(LUT_LEN), lut[k]) for k in range(2)])
    w = np.linspace(0.0, 1.0, N_VESSEL)[:, None]
    return np.ascontiguousarray(((1 - w) * fine[0] + w * fine[1]).astype(np.float32))


def visible_below_rows(lut: np.ndarray) -> int:
    """Rows below the RPE top where tissue can still rise above the noise floor."""
    below = lut[0, (W0 + N_RET) * LUT_UP : (W0 + N_RET + N_BELOW) * LUT_UP : LUT_UP]
    above = np.nonzero(below > -12.0)[0]
    return int(above[-1]) + 4 if len(above) else 8


def bscan_geometry(
    rig,
    v0: np.ndarray,
    dv: np.ndarray,
    n: int,
    t: float,
    truth: ToolTruth,
    v_prev: np.ndarray | None = None,
    flyback_s: float = 0.0,
    with_vessels: bool = True,
) -> BScanGeometry:
    """Where each A-line of the scan ``V = v0 + t dv`` meets the retina and the needle.

    ``v_prev`` (the galvo voltage at the end of the previous B-scan) adds the settling transient
    after a flyback of ``flyback_s``.  With the laser viewing card in, the card (at the focal plane)
    replaces the retina.
    """
    o = rig.cfg.oct
    dz, zd = float(o.depth_spacing_m), float(o.zero_delay_above_focus_m)
    pose = rig.camera_pose()
    tc = -1.0 + (2.0 * np.arange(n) + 1.0) / n
    V = np.asarray(v0, float)[None, :] + tc[:, None] * np.asarray(dv, float)[None, :]
    if v_prev is not None:
        dt = flyback_s + np.arange(n) / o.aline_rate_hz
        V = V + (np.asarray(v_prev, float) - V[0])[None, :] * np.exp(-dt / rig.cfg.galvo.tau_s)[:, None]
    ab = rig.galvo.beam(V)
    b = pose.Rwc[:, 2].copy()
    origins = pose.focal_plane_point(ab) - zd * b
    ent, cosi = rig.needle.ray_hits(origins, b, truth.tip_array, truth.direction_array)
    if rig.viewing_card:
        card = np.full(n, zd / dz)
        return BScanGeometry(
            n=n,
            t_mid=t,
            origins=origins,
            beam=b,
            ab=ab,
            ilm_row=card,
            rpe_row=card.copy(),
            xy=np.zeros((n, 2)),
            vessel=np.zeros(n, np.float32),
            needle_row=ent / dz,
            needle_cos=cosi,
            card=True,
        )
    eye = rig.eye
    lay = eye.ray_layers(origins, b, eye.origin(t))
    tissue = TissueState(truth.indentation, truth.punctured, cast(tuple[float, float], tuple(truth.contact_xy)))
    d_ilm, d_rpe = eye.dimple(lay["xy"], tissue)
    cz = max(-b[2], 1e-6)
    ilm = (lay["s_ilm"] + d_ilm / cz) / dz
    rpe = (lay["s_rpe"] + d_rpe / cz) / dz
    vessel = rig.textures.vessel_at(lay["xy"]).astype(np.float32) if with_vessels else np.zeros(n, np.float32)
    return BScanGeometry(
        n=n,
        t_mid=t,
        origins=origins,
        beam=b,
        ab=ab,
        ilm_row=ilm,
        rpe_row=rpe,
        xy=lay["xy"],
        vessel=vessel,
        needle_row=ent / dz,
        needle_cos=cosi,
    )


class BScanRenderer:
    def __init__(self, rig) -> None:
        self.rig = rig
        o = rig.cfg.oct
        self.n_depth = int(o.n_depth)
        self.dz = float(o.depth_spacing_m)
        self.zd = float(o.zero_delay_above_focus_m)
        depth_mm = np.arange(self.n_depth) * self.dz * 1e3
        focus_mm = self.zd * 1e3
        self.falloff = (
            -o.falloff_db_per_mm * depth_mm
            - o.focus_db_per_mm2 * (depth_mm - focus_mm) ** 2
            + o.falloff_db_per_mm * focus_mm
        ).astype(np.float32)
        self.speckle, self.noise = speckle_tables(self.n_depth, self.falloff)
        self._rows = np.arange(self.n_depth, dtype=np.float32)[:, None]
        self._lut_default = build_lut(rig.eye_params, BScanAppearance())
        self._below_default = visible_below_rows(self._lut_default)

    def geometry(
        self,
        v0: np.ndarray,
        dv: np.ndarray,
        n: int,
        t: float,
        truth: ToolTruth,
        v_prev: np.ndarray | None = None,
        flyback_s: float = 0.0,
    ) -> BScanGeometry:
        return bscan_geometry(self.rig, v0, dv, n, t, truth, v_prev, flyback_s)

    # ---- image ----
    def render(self, geo: BScanGeometry, rng: np.random.Generator, app: BScanAppearance | None = None) -> np.ndarray:
        n, H = geo.n, self.n_depth
        if app is None:
            lut, below_rows = self._lut_default, self._below_default
        else:
            lut = build_lut(self.rig.eye_params, app)
            below_rows = visible_below_rows(lut)
        c0 = int(rng.integers(0, _TABLE_W - n))
        c1 = int(rng.integers(0, _TABLE_W - n))
        noise = self.noise[:, c1 : c1 + n]
        lo, hi = DB_LO, DB_HI
        if app is not None and app.contrast != 1.0:
            hi = lo + (hi - lo) / app.contrast
        alpha = 255.0 / (hi - lo)
        beta = -lo * alpha
        nshift = 0.0 if app is None else float(app.noise_db)
        img = cv2.convertScaleAbs(noise, alpha=alpha, beta=beta + nshift * alpha)
        if geo.card:
            self._draw_card(img, geo, rng, alpha, lo)
            if np.isfinite(geo.needle_row).any():
                self._draw_needle(img, geo, np.isfinite(geo.needle_row), rng, alpha, lo, 0.0)
            return img
        ilm = geo.ilm_row.astype(np.float32)
        rpe = geo.rpe_row.astype(np.float32)
        top = int(np.floor(np.nanmin(ilm))) - 6
        bot = int(np.ceil(np.nanmax(rpe))) + below_rows
        a, b = max(top, 0), min(bot, H)
        if b > a:
            R = self._rows[a:b]
            k = (LUT_UP * N_RET / np.maximum(rpe - ilm, 1.0)).astype(np.float32)
            m = np.subtract(R, ilm)
            m *= k
            m2 = np.subtract(R, rpe - np.float32(N_RET))
            m2 *= np.float32(LUT_UP)
            np.minimum(m, m2, out=m)
            hit = np.isfinite(geo.needle_row)
            if hit.any():
                nr = np.where(hit, geo.needle_row, 1e9).astype(np.float32)
                np.subtract(R, nr, out=m2)
                m2 *= np.float32(1e4)
                np.maximum(m, m2, out=m)
            np.clip(m, -W0 * LUT_UP, (LUT_LEN - W0) * LUT_UP - 1, out=m)
            idx = m.astype(np.int32)
            vb = np.rint(np.clip(geo.vessel, 0.0, 1.0) * (N_VESSEL - 1)).astype(np.int32)
            idx += (vb * lut.shape[1] + W0 * LUT_UP)[None, :]
            tissue = np.take(lut, idx)
            sig = cv2.add(tissue, self.speckle[a:b, c0 : c0 + n])
            if app is not None and app.falloff_scale != 1.0:
                sig += ((app.falloff_scale - 1.0) * self.falloff[a:b])[:, None]
            nz = noise[a:b]
            if nshift != 0.0:
                nz = nz + np.float32(nshift)
            img[a:b] = cv2.convertScaleAbs(cv2.max(sig, nz), alpha=alpha, beta=beta)
        if np.isfinite(geo.needle_row).any():
            self._draw_needle(
                img, geo, np.isfinite(geo.needle_row), rng, alpha, lo, 0.0 if app is None else app.needle_db
            )
        return img

    def _draw_card(
        self, img: np.ndarray, geo: BScanGeometry, rng: np.random.Generator, alpha: float, lo: float
    ) -> None:
        n = geo.n
        r0 = geo.ilm_row
        offs = np.arange(-3, 10)
        rows = np.floor(r0)[None, :] + offs[:, None]
        d = rows + 0.5 - r0[None, :]
        prof = np.where(d < 0, -((d / 1.0) ** 2) * 4.3, -d * 2.5)
        shadow = np.isfinite(geo.needle_row) & (geo.needle_row < r0)
        val = 30.0 + prof + rng.normal(0.0, 4.0, prof.shape) - 40.0 * shadow[None, :]
        rr = rows.astype(np.int64)
        cc = np.broadcast_to(np.arange(n)[None, :], rr.shape)
        inb = (rr >= 0) & (rr < img.shape[0])
        v8 = np.clip((val - lo) * alpha, 0, 255).astype(np.uint8)
        img[rr[inb], cc[inb]] = np.maximum(img[rr[inb], cc[inb]], v8[inb])

    def _draw_needle(
        self,
        img: np.ndarray,
        geo: BScanGeometry,
        hit: np.ndarray,
        rng: np.random.Generator,
        alpha: float,
        lo: float,
        extra_db: float,
    ) -> None:
        H = img.shape[0]
        cols = np.nonzero(hit)[0]
        r0 = geo.needle_row[cols]
        ok = (r0 > -12) & (r0 < H + 2)
        cols, r0 = cols[ok], r0[ok]
        if len(cols) == 0:
            return
        cosi = geo.needle_cos[cols]
        peak = 39.0 + extra_db + 8.0 * cosi**4  # specular when the coating faces the beam
        offs = np.arange(-2, 14)
        rows = np.floor(r0)[None, :] + offs[:, None]
        d = rows + 0.5 - r0[None, :]
        prof = np.where(d < 0, -((d / 0.8) ** 2) * 4.3, -d * 1.6)  # dB: sharp top, decaying tail
        val = peak[None, :] + prof + rng.normal(0.0, 2.0, prof.shape)
        v8 = np.clip((val - lo) * alpha, 0, 255)
        rr = rows.astype(np.int64)
        cc = np.broadcast_to(cols[None, :], rr.shape)
        inb = (rr >= 0) & (rr < H)
        rr, cc, v8 = rr[inb], cc[inb], v8[inb]
        img[rr, cc] = np.maximum(img[rr, cc], v8.astype(np.uint8))
