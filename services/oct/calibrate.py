"""``eyesurg calibrate galvo``: sweep the galvo grid, find the aiming spot, fit X = R V + T, save it.

The procedure of the paper: with the laser viewing card in the field, the beam is parked at each
voltage pair V_i of a predefined grid and the aiming spot X_i is located in the microscope image;
R and T are then the least-squares fit (``calibration.calibrate``), refused with a message saying
what to check when R is near singular or the residuals are too large.  An accepted calibration is
written to the configured file (default ``calibration/galvo_<rig>.json``) with rig id, time and
per-point residuals; the OCT service picks it up at start (and when the file changes).

Run it with the OCT service stopped (the service holds the scanner).  The camera is opened here
directly (``--camera device``, the default) or, when it hangs off the GPU host, its frames are
taken from the bus (``--camera bus``).  On the twin, camera and scanner share one simulated rig,
so the simulated camera sees the simulated beam; ``--camera bus`` is for real hardware.

``sweep_and_fit`` is the routine itself, also used by the service to self-calibrate on the twin.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from services.oct.calibration import CalibrationError, GalvoCalibration, calibrate, find_spot, voltage_grid
from services.oct.settings import CalibrationSettings, OctSettings
from shared.devices import OCTScanner

Grab = Callable[[float], np.ndarray]  # an RGB frame captured after the given time (s)


@dataclass
class SweepResult:
    voltages: np.ndarray  # (N, 2) grid points where the spot was found
    points_px: np.ndarray  # (N, 2)
    missing: list[list[float]] = field(default_factory=list)  # grid points without a spot
    prominence: list[float] = field(default_factory=list)
    image_size: tuple[int, int] = (0, 0)  # (width, height) of the images


def sweep(
    scanner: OCTScanner,
    grab: Grab,
    grid: np.ndarray,
    clock: Callable[[], float],
    *,
    settle_frames: int = 1,
    frames_per_point: int = 2,
    settle_s: float = 0.002,
    log: Callable[[str], None] = lambda s: None,
) -> SweepResult:
    """Park the beam at each grid point and locate the spot (viewing card in for the duration).

    The spot moves from image to image while everything else (card texture, a reflection, an
    instrument left in the field) stays put, so the per-pixel median of all the sweep's images is
    the scene without the spot; it is subtracted before detection.  A point whose spot is hidden
    gives no detection and is left out, as is one cut off by the image edge (its centroid is biased).
    """
    grid = np.asarray(grid, dtype=float)
    images: list[np.ndarray] = []
    scanner.set_viewing_card(True)
    try:
        for v in grid:
            scanner.point_beam(v)
            t_after = clock() + settle_s
            for _ in range(settle_frames):
                grab(t_after)
            frames = [grab(t_after).astype(np.float32) for _ in range(frames_per_point)]
            images.append(np.clip(np.mean(frames, axis=0), 0, 255).astype(np.uint8))
    finally:
        scanner.set_viewing_card(False)
    background = np.median(np.stack(images), axis=0) if len(images) >= 5 else None
    found_v, found_x, missing, prom = [], [], [], []
    for i, (v, img) in enumerate(zip(grid, images)):
        spot = find_spot(img, background=background)
        if spot is None or spot.clipped:
            missing.append(v.tolist())
            why = "no spot found" if spot is None else "spot cut off by the image edge"
            log(f"  point {i:2d}  V = [{v[0]:+.3f}, {v[1]:+.3f}]  {why}")
            continue
        found_v.append(v)
        found_x.append(spot.x_px)
        prom.append(spot.prominence)
        log(f"  point {i:2d}  V = [{v[0]:+.3f}, {v[1]:+.3f}]  spot at ({spot.x_px[0]:7.2f}, {spot.x_px[1]:7.2f}) px")
    size = (int(images[0].shape[1]), int(images[0].shape[0])) if images else (0, 0)
    return SweepResult(np.array(found_v).reshape(-1, 2), np.array(found_x).reshape(-1, 2), missing, prom, size)


MIN_FIT_POINTS = 6


def central_points(res: SweepResult, max_radius_px: float) -> tuple[np.ndarray, list[list[float]]]:
    """Which found spots to fit: those within ``max_radius_px`` of the image centre, unless fewer than
    ``MIN_FIT_POINTS`` are (then all); and the voltages of the ones left out."""
    centre = (np.asarray(res.image_size, float) - 1.0) / 2.0
    keep = np.linalg.norm(res.points_px - centre, axis=1) <= max_radius_px
    if int(keep.sum()) < MIN_FIT_POINTS:
        keep[:] = True
    return keep, res.voltages[~keep].tolist()


def sweep_and_fit(
    scanner: OCTScanner,
    grab: Grab,
    settings: CalibrationSettings,
    rig_id: str,
    clock: Callable[[], float] = time.time,
    log: Callable[[str], None] = lambda s: None,
    grid: np.ndarray | None = None,
) -> GalvoCalibration:
    """The whole calibration; raises ``CalibrationError`` (with what to check) when it must not be used."""
    if grid is None:
        grid = voltage_grid(np.array(settings.grid_v_min), np.array(settings.grid_v_max), settings.grid_n, margin=0.0)
    res = sweep(
        scanner,
        grab,
        grid,
        clock,
        settle_frames=settings.settle_frames,
        frames_per_point=settings.frames_per_point,
        log=log,
    )
    if res.missing and len(res.missing) > len(grid) // 2:
        raise CalibrationError(
            f"no aiming spot in {len(res.missing)} of {len(grid)} images: check that the laser viewing card is in "
            "the field and in focus, the aiming beam is on, and the voltage grid keeps the spot inside the image"
        )
    keep, outer = central_points(res, settings.max_spot_radius_px)
    cal = calibrate(res.voltages[keep], res.points_px[keep], rig_id, clock(), settings.limits())
    cal.notes.update(missing_points=res.missing, grid_points=int(len(grid)))
    if outer:
        cal.notes["outer_points"] = outer
        log(f"  {len(outer)} spots beyond {settings.max_spot_radius_px:g} px of the image centre left out of the fit")
    mag = getattr(grab, "magnification", None)
    if mag:
        cal.notes["magnification"] = float(mag)
    return cal


def report(cal: GalvoCalibration) -> str:
    lines = [
        f"R = {np.array2string(cal.R, precision=4)}  (px/V)",
        f"T = {np.array2string(cal.T, precision=2)}  (px)",
        "per-point residuals (px):",
    ]
    for v, x, r in zip(cal.voltages, cal.points_px, cal.residuals_px):
        lines.append(f"  V = [{v[0]:+.3f}, {v[1]:+.3f}]  X = ({x[0]:7.2f}, {x[1]:7.2f})  residual {r:5.2f}")
    lines.append(
        f"rms {cal.rms_px:.3f} px, max {cal.max_px:.3f} px over {cal.residuals_px.size} points; "
        f"condition number of R {cal.notes.get('condition', float('nan')):.2f}"
    )
    if cal.notes.get("missing_points"):
        lines.append(f"grid points without a spot (left out): {cal.notes['missing_points']}")
    return "\n".join(lines)


class DeviceGrab:
    """Frames from a camera driver (newer than a time), remembering the zoom it reported."""

    def __init__(self, camera: Any) -> None:
        self.camera = camera
        self.magnification: float | None = None  # the zoom the camera reported with the latest frame

    def __call__(self, after: float) -> np.ndarray:
        for _ in range(100):
            f = self.camera.read()
            if f.capture_time >= after:
                self.magnification = f.magnification
                return f.image
        raise RuntimeError("the camera delivers no frame newer than the beam move")


class BusGrab:
    def __init__(self, bus: Any, timeout: float = 2.0) -> None:
        from shared import topics as tp

        self.sub = bus.subscribe(tp.CAMERA_FRAME)
        self.timeout = timeout
        self.magnification: float | None = None

    def __call__(self, after: float) -> np.ndarray:
        deadline = time.monotonic() + 10 * self.timeout
        while time.monotonic() < deadline:
            msg = self.sub.recv(self.timeout)
            if msg is None:
                raise RuntimeError("no camera frames on the bus (is the camera node running?)")
            if msg.header.capture_time >= after:
                self.magnification = float(msg.magnification) or None
                return np.asarray(msg.image)
        raise RuntimeError("no camera frame newer than the beam move")


def open_devices(s: OctSettings, camera_source: str, bus: Any = None) -> tuple[OCTScanner, Grab, list[Any]]:
    """The scanner and a frame source as configured (the twin's camera and scanner share one rig)."""
    from shared.clock import RealClock
    from shared.devices import DeviceContext, make_camera, make_scanner

    context = DeviceContext(clock=RealClock(), seed=s.seed, eye=s.eye)
    scanner = make_scanner(s.scanner.type, context, **s.scanner.options)
    closers: list[Any] = [scanner]
    if camera_source == "bus":
        return scanner, BusGrab(bus), closers
    dev = s.calibration.camera
    camera = make_camera(dev.type, context, **dev.options)
    closers.append(camera)
    return scanner, DeviceGrab(camera), closers


#: The command-line option that sets each calibration setting, for error messages.
OPTION_FOR = {
    "grid_n": "--grid (calibration.grid_n)",
    "grid_v_min": "--v-min (calibration.grid_v_min)",
    "grid_v_max": "--v-max (calibration.grid_v_max)",
    "max_rms_px": "--max-rms (calibration.max_rms_px)",
}


def main(argv: list[str] | None = None) -> int:
    from shared.settings import SettingsError, load_settings

    ap = argparse.ArgumentParser(prog="eyesurg calibrate", description="calibrate the galvo scanner against the camera")
    ap.add_argument("what", choices=["galvo"], help="what to calibrate")
    ap.add_argument("--config", help="OCT service settings (YAML); default $EYESURG_CONFIG, then defaults")
    ap.add_argument("--out", help="calibration file (default: calibration.path, or calibration/galvo_<rig>.json)")
    ap.add_argument(
        "--camera",
        choices=["device", "bus"],
        default="device",
        help="open the camera here, or take its frames from the bus (camera on another host)",
    )
    ap.add_argument("--grid", type=int, help="points per axis of the voltage grid")
    ap.add_argument("--v-min", type=float, nargs=2, metavar=("V1", "V2"), help="lowest grid voltages")
    ap.add_argument("--v-max", type=float, nargs=2, metavar=("V1", "V2"), help="highest grid voltages")
    ap.add_argument("--max-rms", type=float, help="refuse above this rms residual (px)")
    ap.add_argument("--dry-run", action="store_true", help="fit and report, do not save")
    ap.add_argument("--json", action="store_true", help="print the result as JSON")
    ap.add_argument("-q", "--quiet", action="store_true")
    try:
        args = ap.parse_args(argv)
    except SystemExit as exc:  # usage errors and --help: an exit status, not an exception
        return int(exc.code or 0)
    try:
        s = load_settings(OctSettings, args.config)
    except SettingsError as exc:
        print(f"eyesurg calibrate: {exc}", file=sys.stderr)
        return 2
    options = {"grid_n": args.grid, "grid_v_min": args.v_min, "grid_v_max": args.v_max, "max_rms_px": args.max_rms}
    upd = {k: (tuple(v) if isinstance(v, list) else v) for k, v in options.items() if v is not None}
    try:  # through validation, like the settings file (model_copy would skip it)
        cs = CalibrationSettings.model_validate({**s.calibration.model_dump(), **upd})
    except ValidationError as exc:
        for err in exc.errors():
            field = str(err["loc"][0]) if err["loc"] else ""
            where = OPTION_FOR.get(field, f"calibration.{field}" if field else "calibration")
            print(f"eyesurg calibrate: {where}: {err['msg']}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else cs.file_for(s.rig)
    log = (lambda _s: None) if (args.quiet or args.json) else (lambda line: print(line, flush=True))

    session = bus = None
    if args.camera == "bus":
        from shared.bus import ZenohBus
        from shared.service import session_for

        session = session_for(s)
        bus = ZenohBus(session, "calibrate", rig=s.rig, prefix=s.prefix, alive=False)
    closers: list[Any] = []
    try:
        scanner, grab, closers = open_devices(s, args.camera, bus)
        lo, hi = scanner.voltage_limits()
        if np.any(np.array(cs.grid_v_min) < lo) or np.any(np.array(cs.grid_v_max) > hi):
            print(
                f"eyesurg calibrate: grid [{cs.grid_v_min}, {cs.grid_v_max}] exceeds the scanner's voltage "
                f"limits [{lo.tolist()}, {hi.tolist()}]",
                file=sys.stderr,
            )
            return 2
        log(
            f"galvo calibration on rig {s.rig}: {cs.grid_n} x {cs.grid_n} grid over "
            f"{list(cs.grid_v_min)} .. {list(cs.grid_v_max)} V"
        )
        cal = sweep_and_fit(scanner, grab, cs, s.rig, log=log)
    except CalibrationError as exc:
        if args.json:
            print(json.dumps({"ok": False, "error": str(exc)}))
        print(f"eyesurg calibrate: calibration refused: {exc}", file=sys.stderr)
        return 1
    except (RuntimeError, OSError, KeyError) as exc:
        print(f"eyesurg calibrate: device error: {exc}", file=sys.stderr)
        return 3
    finally:
        for c in closers:
            try:
                c.close()
            except Exception:
                pass
        if bus is not None:
            bus.close()
        if session is not None:
            session.close()
    if not args.dry_run:
        try:
            cal.save(out)
        except (CalibrationError, OSError) as exc:
            print(f"eyesurg calibrate: cannot save {out}: {exc}", file=sys.stderr)
            return 3
    if args.json:
        print(json.dumps({"ok": True, "path": None if args.dry_run else str(out), **cal.to_dict()}))
    else:
        log(report(cal))
        log("not saved (--dry-run)" if args.dry_run else f"saved {out}")
    return 0
