"""Microscope camera image formation: the fundus seen from above, the needle, its shadow, the optics.

Per frame: a coarse grid of camera rays is intersected with the (moving) retina and upsampled into a
remap of the eye's fundus texture, which gives perspective, the tilted optical axis, the bowl's
curvature, lens distortion and eye motion in one warp.  The needle is drawn analytically along its
projected axis: a tapered rod whose silhouette and shading are convolved with a defocus blur that
grows with height above the focal plane (so the shaft blurs out towards the handle), over a soft
shadow cast by the slightly oblique illumination.  Then vignetting and illumination fall-off,
specular reflections from the wet surface, colour response and sensor noise.  A laser viewing card
replaces the fundus during galvo calibration and shows the aiming spot (or the scan line).

The needle drawing uses the same ``CameraPose.project`` as ground truth, so labels agree with
images by construction; geometry tests check it against the rendered pixels.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from shared.twin.tool import ToolTruth

GRID_W, GRID_H = 41, 31
_Layer = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]  # flat pixel index, coverage, w, blur/radius


@dataclass
class MicroscopeAppearance:
    """Knobs for domain randomization; the defaults are the rig's look."""

    brightness: float = 1.0
    color_gain: list[float] = field(default_factory=lambda: [1.0, 1.0, 1.0])
    gamma: float = 1.0
    noise_sigma: float | None = None  # None: the rig's
    blur_sigma: float = 0.0  # extra global blur (px)
    vignetting: float | None = None
    specular: float = 1.0
    needle_gray: float = 1.0
    needle_tint: list[float] = field(default_factory=lambda: [1.0, 1.0, 1.0])
    shadow_strength: float | None = None
    defocus_scale: float = 1.0


def _erf(x: np.ndarray) -> np.ndarray:
    # max abs error ~4e-4, much cheaper than scipy on float32
    return np.tanh(x * (1.1283791 + 0.1009 * x * x))


@dataclass
class _RodTables:
    """1 px tables along a rod's projected axis (index 0 at ``lam_lo`` px along ``e`` from ``u0``)."""

    u0: np.ndarray
    e: np.ndarray  # unit axis direction (image px)
    nrm: np.ndarray  # unit normal
    lam_lo: float
    grid: np.ndarray  # lambda of each table entry
    mu: np.ndarray  # axis offset along the normal
    rho: np.ndarray  # radius (px), the tip cap included
    sig: np.ndarray  # blur (px)
    reach: np.ndarray  # how far from the axis the rod's coverage reaches
    gx: np.ndarray  # image position of each entry
    gy: np.ndarray
    ex: np.float32 = field(init=False)  # e and nrm in float32, for the pixel grids
    ey: np.float32 = field(init=False)
    nx: np.float32 = field(init=False)
    ny: np.float32 = field(init=False)

    def __post_init__(self) -> None:
        self.ex, self.ey, self.nx, self.ny = (np.float32(v) for v in (self.e[0], self.e[1], self.nrm[0], self.nrm[1]))


@dataclass
class _RodChunk:
    """A stretch of the axis, lambda in [a, b), evaluated on a ``st`` px grid over the box [x0, x1) x [y0, y1)."""

    st: int
    x0: int
    x1: int
    y0: int
    y1: int
    a: np.float32
    b: np.float32

    @property
    def off(self) -> np.float32:
        return np.float32((self.st - 1) / 2.0)


def _rod_tables(uv: np.ndarray, rho: np.ndarray, sig: np.ndarray, lam_cap: float, rho_cap: float) -> _RodTables:
    u0 = uv[0]
    e = uv[min(len(uv) - 1, 8)] - u0
    if np.linalg.norm(e) < 1e-6:
        e = uv[-1] - u0
    if np.linalg.norm(e) < 1e-6:
        e = np.array([1.0, 0.0])
    e = e / np.linalg.norm(e)
    nrm = np.array([-e[1], e[0]])
    lam = np.maximum.accumulate((uv - u0) @ e)
    mu = (uv - u0) @ nrm
    # uniform 1 px tables along the axis
    lam_lo = float(lam[0] - rho_cap - 4 * sig[0] - 2)
    lam_hi = float(lam[-1])
    grid = np.arange(lam_lo, lam_hi + 1.0, 1.0)
    t_mu = np.interp(grid, lam, mu).astype(np.float32)
    t_rho = np.interp(grid, lam, rho)
    capd = grid - lam_cap
    t_rho = np.where(capd < 0, np.sqrt(np.maximum(rho_cap**2 - capd**2, 0.0)), t_rho).astype(np.float32)
    t_sig = np.interp(grid, lam, sig).astype(np.float32)
    t_reach = t_rho + 2.5 * t_sig + 1.0
    gx = u0[0] + grid * e[0] + t_mu * nrm[0]
    gy = u0[1] + grid * e[1] + t_mu * nrm[1]
    return _RodTables(u0, e, nrm, lam_lo, grid, t_mu, t_rho, t_sig, t_reach, gx, gy)


class MicroscopeRenderer:
    _nt: tuple[np.ndarray, np.ndarray]  # the needle tables _needle_tables cached for _nt_key

    def __init__(self, rig, seed: int = 0) -> None:
        self.rig = rig
        c = rig.cfg.camera
        self.W, self.H = int(c.width), int(c.height)
        gu = (np.arange(GRID_W) + 0.5) * self.W / GRID_W - 0.5
        gv = (np.arange(GRID_H) + 0.5) * self.H / GRID_H - 0.5
        U, V = np.meshgrid(gu, gv)
        self._grid = np.stack([U.ravel(), V.ravel()], axis=1)
        rng = np.random.default_rng([int(seed), 5150])
        n = rng.normal(0.0, 1.0, (self.H + 32, self.W + 32, 3)).astype(np.float32) * float(c.noise_sigma)
        self._npos = np.clip(n, 0, 255).astype(np.uint8)
        self._nneg = np.clip(-n, 0, 255).astype(np.uint8)
        self._spec = self._make_specular(rng)
        self._gain_cache: dict[tuple, np.ndarray] = {}
        self._card = self._make_card(rng)

    # ---- fixed overlays ----
    @property
    def specular_map(self) -> np.ndarray:
        """The camera-side specular reflections (grey, image space) drawn over every frame."""
        return self._spec[..., 0]

    def _make_specular(self, rng: np.random.Generator) -> np.ndarray:
        img = np.zeros((self.H, self.W), np.float32)
        yy, xx = np.mgrid[0 : self.H, 0 : self.W].astype(np.float32)
        for _ in range(int(rng.integers(1, 3))):
            cx, cy = rng.uniform(0.15, 0.85) * self.W, rng.uniform(0.15, 0.85) * self.H
            a, b = rng.uniform(12, 40), rng.uniform(6, 18)
            th = rng.uniform(0, np.pi)
            dx, dy = xx - cx, yy - cy
            u = (dx * np.cos(th) + dy * np.sin(th)) / a
            v = (-dx * np.sin(th) + dy * np.cos(th)) / b
            img += rng.uniform(70, 140) * np.exp(-((u * u + v * v) ** 1.5))
        for _ in range(int(rng.integers(6, 16))):
            cx, cy = rng.uniform(0, self.W), rng.uniform(0, self.H)
            s = rng.uniform(0.8, 2.0)
            img += rng.uniform(60, 200) * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * s * s))
        return np.repeat(np.clip(img, 0, 255).astype(np.uint8)[..., None], 3, axis=2)

    def _make_card(self, rng: np.random.Generator) -> np.ndarray:
        n = cv2.GaussianBlur(rng.standard_normal((self.H, self.W)).astype(np.float32), (0, 0), 1.2)
        base = np.array([196.0, 204.0, 200.0], np.float32)
        return np.clip(base[None, None, :] * (1 + 0.05 * n[..., None]), 0, 255).astype(np.uint8)

    def _gain(self, closed: bool, vignetting: float, brightness: float) -> np.ndarray:
        """Vignetting, illumination hot spot and brightness (and the pupil stop if ``closed``), x128 uint8."""
        key = (closed, round(vignetting, 3), round(brightness, 3))
        g = self._gain_cache.get(key)
        if g is None:
            c = self.rig.cfg.camera
            yy, xx = np.mgrid[0 : self.H, 0 : self.W].astype(np.float32)
            cx, cy = self.W / 2 + 25.0, self.H / 2 - 15.0
            r2 = ((xx - cx) ** 2 + (yy - cy) ** 2) / (self.W**2 / 4 + self.H**2 / 4)
            gain = (1.0 - vignetting * r2) * (1.0 + 0.12 * np.exp(-r2 / 0.15))
            if closed:
                rp = np.sqrt((xx - self.W / 2) ** 2 + (yy - self.H / 2) ** 2)
                gain *= 1.0 / (1.0 + np.exp((rp - c.closed_eye_pupil_px) / 6.0))
            g = np.clip(gain * brightness * 128.0, 0, 255).astype(np.uint8)
            g = np.repeat(g[..., None], 3, axis=2)
            if len(self._gain_cache) > 8:
                self._gain_cache.clear()
            self._gain_cache[key] = g
        return g

    # ---- background ----
    def background_maps(self, pose, origin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        eye = self.rig.eye
        key = (pose.F.tobytes(), pose.Rwc.tobytes(), pose.f_px, pose.k1, pose.k2, pose.pp.tobytes())
        if getattr(self, "_ray_key", None) != key:  # rays change only with the optics, not with eye motion
            self._ray_key, self._rays = key, pose.rays(self._grid)
        C, d = self._rays
        centre = origin + np.array([0.0, 0.0, eye.R])
        rel = np.broadcast_to(C - centre, d.shape)
        B = np.einsum("ij,ij->i", rel, d)
        Cq = np.einsum("ij,ij->i", rel, rel) - (eye.R - eye.params.thickness_mean_m) ** 2
        s = -B + np.sqrt(np.maximum(B * B - Cq, 0.0))
        P = C + s[:, None] * d
        tex = self.rig.textures.to_tex(P[:, :2] - origin[:2]).astype(np.float32)
        mx = cv2.resize(tex[:, 0].reshape(GRID_H, GRID_W), (self.W, self.H), interpolation=cv2.INTER_LINEAR)
        my = cv2.resize(tex[:, 1].reshape(GRID_H, GRID_W), (self.W, self.H), interpolation=cv2.INTER_LINEAR)
        return mx, my

    # ---- needle ----
    def _axis_samples(self, pose, truth: ToolTruth) -> dict[str, np.ndarray]:
        nd = self.rig.needle
        s = np.concatenate([np.linspace(0.0, 0.3e-3, 25), np.linspace(0.3e-3, nd.length, 80)[1:]])
        tip, d = truth.tip_array, truth.direction_array
        P = tip[None, :] - s[:, None] * d[None, :]
        uv, depth = pose.project_depth(P)
        return {"s": s, "P": P, "uv": uv, "depth": depth, "r": nd.radius(s)}

    def _rod_layers(
        self,
        uv: np.ndarray,
        rho: np.ndarray,
        sig: np.ndarray,
        lam_cap: float,
        rho_cap: float,
        exact: bool = True,
        min_stride: int = 1,
    ) -> list[_Layer]:
        """Pixels covered by a blurred tapered rod: (flat pixel index, coverage, cross-section w, blur/radius).

        ``uv`` (K, 2) projected axis samples from the tip; ``rho`` radius (px); ``sig`` blur (px); the tip
        is a cap of radius ``rho_cap`` centred ``lam_cap`` px behind the tip point.  Work is done in
        chunks along the axis so that only a band around the rod is visited; blurred parts are
        evaluated on a 2-4 px grid, per pixel when ``exact`` (else each block takes its centre's value).
        """
        t = _rod_tables(uv, rho, sig, lam_cap, rho_cap)
        # visible extent: the part of the axis whose band touches the image
        vis = (t.gx > -t.reach) & (t.gx < self.W + t.reach) & (t.gy > -t.reach) & (t.gy < self.H + t.reach)
        if not vis.any():
            return []
        i_end = int(np.nonzero(vis)[0][-1]) + 1
        out = []
        i = int(np.nonzero(vis)[0][0])
        while i < i_end:
            smin = float(t.sig[i])
            st = max(min_stride, 1 if smin < 2.0 else (2 if smin < 5.0 else (3 if smin < 9.0 else 4)))
            j = min(i + (40 if st == 1 else 90), i_end)
            reach = float(t.reach[i:j].max())
            xs_, ys_ = t.gx[i:j], t.gy[i:j]
            x0 = int(max(np.floor(xs_.min() - reach), 0))
            x1 = int(min(np.ceil(xs_.max() + reach) + 1, self.W))
            y0 = int(max(np.floor(ys_.min() - reach), 0))
            y1 = int(min(np.ceil(ys_.max() + reach) + 1, self.H))
            a_, b_ = np.float32(t.grid[i]), np.float32(t.grid[i] + (j - i))
            i = j
            if x1 <= x0 or y1 <= y0:
                continue
            c = _RodChunk(st, x0, x1, y0, y1, a_, b_)
            layer = self._chunk_layer(t, c) if exact or st == 1 else self._chunk_blocks_layer(t, c)
            if layer is not None:
                out.append(layer)
        return out

    def _chunk_candidates(self, t: _RodTables, c: _RodChunk) -> tuple[np.ndarray, ...] | None:
        """The chunk's grid points near the rod: (rows, cols, table index, |w|, w, lambda), or None."""
        st = c.st
        xs = np.arange(c.x0, c.x1, st, dtype=np.float32) + c.off - np.float32(t.u0[0])
        ys = np.arange(c.y0, c.y1, st, dtype=np.float32) + c.off - np.float32(t.u0[1])
        L = ys[:, None] * t.ey + xs[None, :] * t.ex
        M = ys[:, None] * t.ny + xs[None, :] * t.nx
        k = np.clip(L - np.float32(t.lam_lo), 0, len(t.grid) - 1).astype(np.int32)
        dm = np.abs(M - t.mu[k])
        lim = t.reach[k] + np.float32(st)
        sel = (L >= c.a - st) & (L < c.b + st) & (dm < lim)
        yy, xx = np.nonzero(sel)
        if len(yy) == 0:
            return None
        ks = k[yy, xx]
        d = dm[yy, xx]
        w = M[yy, xx] - t.mu[ks]
        Ls = L[yy, xx]
        return yy * st + c.y0, xx * st + c.x0, ks, d, w, Ls

    def _chunk_blocks_layer(self, t: _RodTables, c: _RodChunk) -> _Layer | None:
        """A chunk on its ``st`` px grid, each block taking its centre's value (pixels kept by their own lambda)."""
        cand = self._chunk_candidates(t, c)
        if cand is None:
            return None
        px_y, px_x, ks, d, w, Ls = cand
        st, off = c.st, c.off
        rr = t.rho[ks]
        ss = t.sig[ks]
        kk = np.float32(1.0 / np.sqrt(2.0)) / ss
        cov = 0.5 * (_erf((rr - d) * kk) + _erf((rr + d) * kk))
        ok = cov > 0.008
        oy, ox = np.divmod(np.arange(st * st), st)
        py = (px_y[ok][:, None] + oy[None, :]).ravel()
        pxx = (px_x[ok][:, None] + ox[None, :]).ravel()
        dl = (oy.astype(np.float32) - off) * t.ey + (ox.astype(np.float32) - off) * t.ex
        Lp = (Ls[ok][:, None] + dl[None, :]).ravel()
        keep = (py < c.y1) & (pxx < c.x1) & (Lp >= c.a) & (Lp < c.b)
        rr_ = np.maximum(rr[ok], 0.3)
        rep = lambda v: np.repeat(v, st * st)[keep]  # noqa: E731
        return (
            (py[keep] * self.W + pxx[keep]),
            rep(cov[ok].astype(np.float32)),
            rep(np.clip(w[ok] / rr_, -1.5, 1.5).astype(np.float32)),
            rep(ss[ok] / rr_),
        )

    def _chunk_layer(self, t: _RodTables, c: _RodChunk) -> _Layer | None:
        """A chunk per pixel: blocks of the ``st`` px grid are expanded into their pixels, keeping those
        whose own lambda is in this chunk."""
        cand = self._chunk_candidates(t, c)
        if cand is None:
            return None
        px_y, px_x, ks, d, w, Ls = cand
        st, off = c.st, c.off
        if st > 1:
            oy, ox = np.divmod(np.arange(st * st), st)
            px_y = (px_y[:, None] + oy[None, :]).ravel()
            px_x = (px_x[:, None] + ox[None, :]).ravel()
            dly = oy.astype(np.float32) - off
            dlx = ox.astype(np.float32) - off
            Ls = (Ls[:, None] + (dly * t.ey + dlx * t.ex)[None, :]).ravel()
            w = (w[:, None] + (dly * t.ny + dlx * t.nx)[None, :]).ravel()
            ks = np.repeat(ks, st * st)
            keep = (px_y < c.y1) & (px_x < c.x1)
            d = np.abs(w)
        else:
            keep = np.ones(len(px_y), bool)
        keep &= (Ls >= c.a) & (Ls < c.b)
        if not keep.all():
            px_y, px_x, ks, d, w = px_y[keep], px_x[keep], ks[keep], d[keep], w[keep]
        rr = t.rho[ks]
        ss = t.sig[ks]
        kk = np.float32(1.0 / np.sqrt(2.0)) / ss
        cov = 0.5 * (_erf((rr - d) * kk) + _erf((rr + d) * kk))
        ok = cov > 0.008
        rr_ = np.maximum(rr[ok], 0.3)
        return (
            (px_y[ok] * self.W + px_x[ok]),
            cov[ok].astype(np.float32),
            np.clip(w[ok] / rr_, -1.5, 1.5).astype(np.float32),
            ss[ok] / rr_,
        )

    def _draw_needle(
        self, img: np.ndarray, pose, truth: ToolTruth, origin: np.ndarray, app: MicroscopeAppearance
    ) -> None:
        c = self.rig.cfg.camera
        smp = self._axis_samples(pose, truth)
        h = pose.height_above_focus(smp["P"])
        k_px = pose.f_px / smp["depth"]
        rho = smp["r"] * k_px
        sig = np.maximum(0.45, c.defocus_px_per_mm * app.defocus_scale * np.abs(h) * 1e3 * pose.mag)
        r_tip = self.rig.needle.r_tip
        i_cap = int(np.argmin(np.abs(smp["s"] - r_tip)))
        e = smp["uv"][min(8, len(smp["uv"]) - 1)] - smp["uv"][0]
        e = e / max(np.linalg.norm(e), 1e-9)
        lam_cap = float((smp["uv"][i_cap] - smp["uv"][0]) @ e)
        rho_cap = float(r_tip * k_px[0])
        rho_cone = np.where(smp["s"] < r_tip, rho_cap, rho)
        flat_img = img.reshape(-1, 3)
        strength = c.shadow_strength if app.shadow_strength is None else app.shadow_strength
        if strength > 0:  # shadow on the retina from the oblique illumination
            eye = self.rig.eye
            te = truth.tip_array - origin
            z_ret = origin[2] + float(eye.ilm_height(te[0], te[1])) - truth.indentation
            la, az = np.deg2rad(c.light_tilt_deg), np.deg2rad(c.light_azimuth_deg)
            Ld = np.array([np.sin(la) * np.cos(az), np.sin(la) * np.sin(az), np.cos(la)])
            hz = np.maximum(smp["P"][:, 2] - z_ret, 0.0)
            Ps = smp["P"] - Ld[None, :] * (hz / Ld[2])[:, None]
            uvs = pose.project(Ps)
            sig_s = 0.6 + 0.035 * hz / (c.pixel_size_m / pose.mag) + 0.2 * sig
            layers = self._rod_layers(uvs, rho_cone, sig_s, lam_cap, rho_cap, exact=False, min_stride=2)
            for flat, cov, _, _ in layers:
                px = flat_img[flat].astype(np.float32)
                flat_img[flat] = (px * (1.0 - strength * cov)[:, None]).astype(np.uint8)
        A, B = self._needle_tables(app)
        nw, ns = A.shape[0], A.shape[1]
        for flat, cov, w, sr in self._rod_layers(smp["uv"], rho_cone, sig, lam_cap, rho_cap):
            iw = np.clip((w + 1.5) * np.float32((nw - 1) / 3.0) + np.float32(0.5), 0, nw - 1).astype(np.int32)
            js = np.minimum(sr * np.float32((ns - 1) / 4.0) + np.float32(0.5), ns - 1).astype(np.int32)
            iw *= ns
            idx = iw + js
            a = A.reshape(-1, 3)[idx]
            b = B.reshape(-1)[idx]
            px = flat_img[flat].astype(np.float32)
            # out = px + cov (col - px) with col = A + B px (coating mirrors the fundus, plus the light)
            f = 1.0 - cov * (1.0 - b)
            flat_img[flat] = np.clip(px * f[:, None] + cov[:, None] * a, 0, 255).astype(np.uint8)

    def _needle_tables(self, app: MicroscopeAppearance) -> tuple[np.ndarray, np.ndarray]:
        """Needle colour as ``A + B * background`` over (cross-section w in [-1.5, 1.5], blur/radius in [0, 4])."""
        key = (app.needle_gray, tuple(app.needle_tint))
        if getattr(self, "_nt_key", None) == key:
            return self._nt
        g = app.needle_gray
        tint = np.asarray(app.needle_tint, np.float32)
        body = np.array([118.0, 108.0, 104.0], np.float32) * g * tint
        dark = np.array([42.0, 36.0, 36.0], np.float32) * g * tint
        spec = np.array([252.0, 248.0, 242.0], np.float32) * min(1.0, g * 1.1)
        w = np.linspace(-1.5, 1.5, 97, dtype=np.float32)[:, None]
        sr = np.linspace(0.0, 4.0, 33, dtype=np.float32)[None, :]
        sw = np.sqrt(0.01 + 0.36 * sr * sr)
        ww = w / np.sqrt(1.0 + 0.64 * sr * sr)
        facing = np.sqrt(np.clip(1.0 - ww * ww, 0.0, 1.0))
        hi = 0.85 * np.exp(-((ww - 0.18) ** 2) / (2 * sw * sw)) * np.sqrt(0.10 / sw)
        rim = np.exp(-((np.abs(ww) - 0.85) ** 2) / (2 * (0.08 + 0.5 * sr) ** 2)) * 0.25
        h = np.clip(hi + rim, 0.0, 1.0)
        base = dark[None, None, :] + facing[..., None] * (body - dark)[None, None, :]
        A = (0.6 * base * (1 - h[..., None]) + h[..., None] * spec[None, None, :]).astype(np.float32)
        B = (0.45 * (0.4 + facing) * (1 - h)).astype(np.float32)
        self._nt_key, self._nt = key, (A, B)
        return A, B

    def _draw_dimple(self, img: np.ndarray, pose, truth: ToolTruth, origin: np.ndarray) -> None:
        """Light reflex of the indentation (bright ring), and the whitening at a puncture site."""
        if truth.indentation <= 0 and not truth.punctured:
            return
        eye = self.rig.eye
        cx, cy = truth.contact_xy
        z = origin[2] + float(eye.ilm_height(cx, cy)) - truth.indentation
        uv = pose.project(np.array([origin[0] + cx, origin[1] + cy, z]))
        px = self.rig.cfg.camera.pixel_size_m / pose.mag
        sg = eye.params.indent_sigma_m / px
        R = int(3 * sg) + 2
        x0, x1 = int(max(uv[0] - R, 0)), int(min(uv[0] + R + 1, self.W))
        y0, y1 = int(max(uv[1] - R, 0)), int(min(uv[1] + R + 1, self.H))
        if x1 <= x0 or y1 <= y0:
            return
        yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float32)
        r2 = ((xx - uv[0]) ** 2 + (yy - uv[1]) ** 2) / (sg * sg)
        depth = truth.indentation / max(eye.params.puncture_threshold_m, 1e-9)
        f = 1.0 + 0.35 * depth * (r2 * np.exp(1.0 - r2) - 0.6 * np.exp(-r2 * 2.0))
        if truth.punctured:
            f += 0.25 * np.exp(-r2 * (sg * px / 70e-6) ** 2)
        roi = img[y0:y1, x0:x1].astype(np.float32)
        img[y0:y1, x0:x1] = np.clip(roi * f[..., None], 0, 255).astype(np.uint8)

    def _draw_card_beam(self, img: np.ndarray, pose) -> None:
        rig = self.rig
        if rig.beam_parked is not None:
            V = np.asarray(rig.beam_parked, float)[None, :]
        elif rig.scan_line is not None:
            v0, dv = rig.scan_line
            t = np.linspace(-1, 1, 64)[:, None]
            V = v0[None, :] + t * dv[None, :]
        else:
            return
        uv = pose.project(pose.focal_plane_point(rig.galvo.beam(V)))
        x0 = int(max(np.floor(uv[:, 0].min()) - 12, 0))
        x1 = int(min(np.ceil(uv[:, 0].max()) + 13, self.W))
        y0 = int(max(np.floor(uv[:, 1].min()) - 12, 0))
        y1 = int(min(np.ceil(uv[:, 1].max()) + 13, self.H))
        if x1 <= x0 or y1 <= y0:
            return
        yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float32)
        inten = np.zeros_like(xx)
        for p in uv:
            inten = np.maximum(inten, np.exp(-((xx - p[0]) ** 2 + (yy - p[1]) ** 2) / (2 * 4.5**2)))
        glow = np.array([90.0, 255.0, 60.0], np.float32)
        roi = img[y0:y1, x0:x1].astype(np.float32)
        a = np.clip(inten * 1.3, 0, 1)[..., None]
        img[y0:y1, x0:x1] = np.clip(roi * (1 - a) + a * glow + 160 * inten[..., None] ** 3, 0, 255).astype(np.uint8)

    # ---- frame ----
    def render(
        self, truth: ToolTruth | None, t: float, rng: np.random.Generator, app: MicroscopeAppearance | None = None
    ) -> np.ndarray:
        rig = self.rig
        c = rig.cfg.camera
        app = app or MicroscopeAppearance()
        pose = rig.camera_pose()
        origin = rig.eye.origin(t)
        if rig.viewing_card:
            img = self._card.copy()
            self._draw_card_beam(img, pose)
        else:
            mx, my = self.background_maps(pose, origin)
            img = cv2.cvtColor(
                cv2.remap(rig.textures.rgba, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT),
                cv2.COLOR_RGBA2RGB,
            )
            if truth is not None:
                self._draw_dimple(img, pose, truth, origin)
        vig = c.vignetting if app.vignetting is None else app.vignetting
        img = cv2.multiply(img, self._gain(False, vig, app.brightness), scale=1.0 / 128.0)
        if truth is not None:
            self._draw_needle(img, pose, truth, origin, app)
        if rig.closed_eye:  # everything inside the eye is seen through the pupil
            img = cv2.multiply(img, self._gain(True, 0.0, 1.0), scale=1.0 / 128.0)
        if app.specular > 0 and not rig.viewing_card:
            spec = self._spec if app.specular == 1.0 else cv2.convertScaleAbs(self._spec, alpha=app.specular)
            if rig.closed_eye:
                spec = cv2.multiply(spec, self._gain(True, 0.0, 1.0), scale=1.0 / 128.0)
            img = cv2.add(img, spec)
        if app.color_gain != [1.0, 1.0, 1.0] or app.gamma != 1.0:
            x = np.arange(256, dtype=np.float32) / 255.0
            lut = np.stack([np.clip(255.0 * np.clip(x * gch, 0, 1) ** app.gamma, 0, 255) for gch in app.color_gain], 1)
            img = cv2.LUT(img, lut.astype(np.uint8).reshape(256, 1, 3))
        if app.blur_sigma > 0.05:
            img = cv2.GaussianBlur(img, (0, 0), app.blur_sigma)
        if app.noise_sigma is None:
            dy, dx = int(rng.integers(0, 32)), int(rng.integers(0, 32))
            img = cv2.add(img, self._npos[dy : dy + self.H, dx : dx + self.W])
            img = cv2.subtract(img, self._nneg[dy : dy + self.H, dx : dx + self.W])
        elif app.noise_sigma > 0:
            n = rng.normal(0.0, app.noise_sigma, img.shape).astype(np.float32)
            img = np.clip(img.astype(np.float32) + n, 0, 255).astype(np.uint8)
        return img
