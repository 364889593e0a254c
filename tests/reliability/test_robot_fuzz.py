"""Bad perception never moves the robot: fuzzed detections and B-scan perceptions into ``RobotNode``.

Two levels:

* The node's converters (``to_detection``, ``to_bscan``) over any message the decoder accepts:
  they must not raise, and what they mark usable must be physically possible (a tip inside the
  image, layers inside the B-scan with the RPE below the ILM, positive spacings).
* The whole node (``RobotNode`` with the twin's ``SimRobot`` on a ``LocalBus`` and ``SimClock``),
  driven like the live system: the operator confirms the entry, clicks a microscope goal and
  presses start/resume at random cycles, while the inference side publishes only bad
  perception (or raw garbage).  The robot must never move on bad microscope detections, and
  with a good microscope detection but bad B-scans the tip must never go deeper.

Cases the node does not handle yet are marked ``xfail(strict=True)`` with the reproduction, so
they turn into failures (and the marks must go) once the node is fixed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, example, given, settings
from hypothesis import strategies as st

from services.robot.logic.settings import PerceptionSettings
from services.robot.logic.types import BScanPerception as BScanObs
from services.robot.logic.workflow import MOTION_STATES, TaskState
from services.robot.node import RobotNode, to_bscan, to_detection
from shared import messages as m
from shared import topics as tp
from shared.bus import LocalBus, LocalHub
from shared.clock import SimClock
from shared.devices import make_robot
from shared.twin.rig import Rig

_HC = [HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much]
NODE = settings(max_examples=8, deadline=None, suppress_health_check=_HC)
UNIT = settings(max_examples=150, deadline=None, suppress_health_check=_HC)
#: Known-bug properties: explicit reproductions first, no shrinking (they are expected to fail).
FEW = settings(
    max_examples=20, deadline=None, suppress_health_check=_HC, phases=[Phase.explicit, Phase.reuse, Phase.generate]
)

W, H = 640, 480
GOAL_PX = (320.0, 240.0)
N_ALINES, N_DEPTH = 512, 1024
DT = 0.02
#: A layer missing from this column on (and at the tip's column, 256) leaves fewer lit columns within reach
#: of the tip than the shadow fit needs, so nothing can say how deep the tip is.
UNUSABLE_NAN_FROM = N_ALINES // 2 - BScanObs.LAYER_REACH_COLS + BScanObs.LAYER_MIN_SUPPORT - 1

BUG_OUT_OF_IMAGE = (
    "BUG services/robot/node.py to_detection: a visible detection outside the image (e.g. tip_px=(1e9, -5) "
    "in a 640x480 image) or with image_width/height <= 0 is passed on as valid; the workflow starts navigation on it"
)
BUG_DEPTHS = (
    "BUG services/robot/node.py to_bscan: impossible layer depths (ILM/RPE rows outside [0, n_depth), RPE above "
    "the ILM) or a tip row outside the B-scan are passed on as valid; with ILM row 3000 in a 1024-row B-scan the "
    "robot lowers the tip (84 µm in 3 s), and the supervisor's depth guard allows it"
)
BUG_GEOMETRY = (
    "BUG services/robot/node.py to_bscan: geometry.n_alines < 0 raises ValueError (np.full) and a huge n_alines "
    "raises MemoryError inside control_step; spacings <= 0 are accepted"
)


# ---- strategies ----------------------------------------------------------------------------------

finite = st.floats(-1e9, 1e9, allow_nan=False)
conf_ok = st.floats(0.6, 1.0)


def _detection(
    tip: tuple[float, float], *, visible: bool = True, confidence: float = 0.9, w: int = W, h: int = H
) -> m.ToolDetection:
    return m.ToolDetection(
        tip_px=np.array(tip, float),
        base_px=np.array([tip[0] - 70.0, tip[1]]),
        confidence=confidence,
        visible=visible,
        image_width=w,
        image_height=h,
    )


GOOD_DETECTION = _detection(GOAL_PX)


@st.composite
def out_of_image_detection(draw) -> m.ToolDetection:
    w, h = draw(st.integers(1, 4096)), draw(st.integers(1, 4096))
    u_out = st.floats(-1e9, -1e-3) | st.floats(float(w), 1e9)
    v_out = st.floats(-1e9, -1e-3) | st.floats(float(h), 1e9)
    u_in, v_in = st.floats(0.0, w - 1e-3), st.floats(0.0, h - 1e-3)
    u, v = draw(
        st.sampled_from(["u", "v", "both"]).flatmap(
            lambda which: st.tuples(u_out if which != "v" else u_in, v_out if which != "u" else v_in)
        )
    )
    return _detection((u, v), confidence=draw(conf_ok), w=w, h=h)


@st.composite
def bad_size_detection(draw) -> m.ToolDetection:
    w = draw(st.integers(-(2**31), 0))
    h = draw(st.integers(-(2**31), 4096))
    if draw(st.booleans()):
        w, h = h, w
    return _detection(GOAL_PX, confidence=draw(conf_ok), w=w, h=h)


@st.composite
def handled_bad_detection(draw) -> m.ToolDetection | bytes:
    kind = draw(st.sampled_from(["invisible", "low_confidence", "nan", "garbage"]))
    if kind == "invisible":
        return _detection((draw(finite), draw(finite)), visible=False, confidence=draw(conf_ok))
    if kind == "low_confidence":
        return _detection(
            GOAL_PX, confidence=draw(st.floats(-1e6, PerceptionSettings().min_confidence, exclude_max=True))
        )
    if kind == "nan":  # encode refuses it; a foreign sender's bytes, which every receiver's decoder refuses
        return _unchecked(_detection((math.nan, draw(finite)) if draw(st.booleans()) else (draw(finite), math.inf)))
    return draw(st.binary(max_size=64))


def _layers(ilm: float, rpe: float, n: int = N_ALINES) -> tuple[np.ndarray, np.ndarray]:
    return np.full(n, ilm, np.float32), np.full(n, rpe, np.float32)


def _bscan(
    tip=(256.0, 100.0),
    ilm=300.0,
    rpe=380.0,
    *,
    visible=True,
    confidence=0.9,
    n=N_ALINES,
    n_depth=N_DEPTH,
    valid=True,
    layer_len=None,
    aline_m=5.3e-6,
    depth_m=2.6e-6,
) -> m.BScanPerception:
    k = n if layer_len is None else layer_len
    i, r = _layers(ilm, rpe, k)
    return m.BScanPerception(
        tip_px=np.array(tip, float),
        base_px=np.array([tip[0] - 100.0, tip[1] - 50.0]),
        tool_confidence=confidence,
        tool_visible=visible,
        ilm_row=i,
        rpe_row=r,
        layer_valid=np.full(k, valid),
        geometry=m.ScanGeometry(n_alines=n, n_depth=n_depth, aline_spacing_m=aline_m, depth_spacing_m=depth_m),
    )


@st.composite
def impossible_depth_bscan(draw) -> m.BScanPerception:
    kind = draw(st.sampled_from(["below_image", "above_image", "rpe_above_ilm", "tip_outside"]))
    if kind == "below_image":  # layers deeper than the B-scan reaches
        ilm = draw(st.floats(float(N_DEPTH), 1e6))
        return _bscan(ilm=ilm, rpe=ilm + draw(st.floats(1.0, 200.0)))
    if kind == "above_image":  # layers and tip above row 0
        ilm = draw(st.floats(-1e6, -1.0))
        return _bscan(tip=(256.0, ilm - draw(st.floats(50.0, 1e4))), ilm=ilm, rpe=ilm + 80.0)
    if kind == "rpe_above_ilm":
        ilm = draw(st.floats(200.0, N_DEPTH - 1.0))
        return _bscan(ilm=ilm, rpe=draw(st.floats(101.0, ilm - 1.0)) if ilm > 102 else 101.0)
    return _bscan(tip=(256.0, draw(st.floats(-1e6, -1.0))), ilm=300.0, rpe=380.0)


@st.composite
def handled_bad_bscan(draw) -> m.BScanPerception | bytes:
    kind = draw(
        st.sampled_from(
            [
                "invisible",
                "low_confidence",
                "nan_layers",
                "invalid_layers",
                "mismatch",
                "tip_column_outside",
                "nan_tip",
                "garbage",
            ]
        )
    )
    if kind == "invisible":
        return _bscan(visible=False)
    if kind == "low_confidence":
        return _bscan(confidence=draw(st.floats(-1e6, PerceptionSettings().min_confidence, exclude_max=True)))
    if kind == "nan_layers":
        b = _bscan()
        which = draw(st.sampled_from(["ilm_row", "rpe_row"]))
        a = getattr(b, which).copy()
        # Too few segmented columns within reach of the tip for the shadow fit (BScanObs._layer_at): with
        # more, the layer below the tip is estimated from its lit neighbours and the frame is usable.
        a[draw(st.integers(0, UNUSABLE_NAN_FROM)) :] = np.nan
        a[N_ALINES // 2] = np.nan  # the tip's column
        setattr(b, which, a)
        return b
    if kind == "invalid_layers":
        return _bscan(valid=False)
    if kind == "mismatch":
        return _bscan(layer_len=draw(st.integers(0, 2 * N_ALINES).filter(lambda k: k != N_ALINES)))
    if kind == "tip_column_outside":
        return _bscan(tip=(draw(st.floats(-1e6, -1.0) | st.floats(float(N_ALINES), 1e6)), 100.0))
    if kind == "nan_tip":
        return _unchecked(_bscan(tip=(256.0, math.nan)))
    return draw(st.binary(max_size=64))


def _unchecked(msg: m.ToolDetection | m.BScanPerception) -> bytes:
    """``msg`` as bytes although ``encode`` refuses its non-finite tip/base (what a faulty sender sends)."""
    clean = replace(msg, tip_px=np.nan_to_num(msg.tip_px), base_px=np.nan_to_num(msg.base_px))
    env = msgpack.unpackb(m.encode(clean), raw=False)
    for name in ("tip_px", "base_px"):
        env["m"][name][2] = np.asarray(getattr(msg, name), "<f8").tobytes()
    return msgpack.packb(env, use_bin_type=True)


# ---- the converters -----------------------------------------------------------------------------


def _roundtrip(msg: m.Message) -> m.Message:
    return m.decode(m.encode(msg), type(msg))


def _sane_detection(d) -> list[str]:
    w, h = d.image_size
    out = []
    if d.zoom_centre_px is not None and not (0.0 <= d.zoom_centre_px[0] < w and 0.0 <= d.zoom_centre_px[1] < h):
        out.append(f"zoom centre {d.zoom_centre_px} outside {w}x{h}")
    if d.tip_px is None:
        return out
    u, v = d.tip_px
    if not (w > 0 and h > 0):
        out.append(f"image size {d.image_size}")
    if not (0.0 <= u < w and 0.0 <= v < h):
        out.append(f"tip {d.tip_px} outside {w}x{h}")
    return out


def _sane_bscan(b) -> list[str]:
    if b is None:  # refused outright: nothing reaches the controller
        return []
    g = b.geometry
    out = []
    if b.tip_px is not None and not (0.0 <= b.tip_px[1] < g.n_depth):
        out.append(f"tip row {b.tip_px[1]} outside [0, {g.n_depth})")
    ok = np.asarray(b.layer_valid, bool)
    if ok.any():
        if not (g.aline_spacing_m > 0 and g.depth_spacing_m > 0 and g.n_depth > 0):
            out.append(f"usable layers with geometry {g}")
        ilm, rpe = np.asarray(b.ilm_row)[ok], np.asarray(b.rpe_row)[ok]
        if not (np.isfinite(ilm).all() and np.isfinite(rpe).all()):
            out.append("non-finite rows marked valid")
        elif (ilm < 0).any() or (rpe >= g.n_depth).any() or (rpe < ilm).any():
            out.append("layer rows outside the B-scan or RPE above the ILM marked valid")
    return out


@UNIT
@given(x=finite, y=finite, conf=st.floats(-1e6, 1e6))
def test_invisible_detections_carry_no_tip(x, y, conf):
    d = to_detection(_roundtrip(_detection((x, y), visible=False, confidence=conf)), 1.0)
    assert d.tip_px is None and d.base_px is None and d.confidence == 0.0


@UNIT
@given(data=st.data())
def test_nan_layer_rows_are_never_usable(data):
    n = data.draw(st.integers(0, 64))
    k = data.draw(st.sampled_from([n, n + 1, max(0, n - 1)]))
    rows = st.floats(width=32, allow_nan=True, allow_infinity=False)
    ilm = np.array(data.draw(st.lists(rows, min_size=k, max_size=k)), np.float32)
    rpe = np.array(data.draw(st.lists(rows, min_size=k, max_size=k)), np.float32)
    valid = np.array(data.draw(st.lists(st.booleans(), min_size=k, max_size=k)), bool)
    msg = _roundtrip(
        m.BScanPerception(
            ilm_row=ilm,
            rpe_row=rpe,
            layer_valid=valid,
            tool_visible=True,
            tip_px=np.array([n / 2, 10.0]),
            geometry=m.ScanGeometry(n_alines=n),
        )
    )
    b = to_bscan(msg, 1.0)
    if n == 0:  # no A-lines: an impossible geometry is no B-scan at all
        assert b is None
        return
    assert len(b.layer_valid) == n
    if k != n:
        assert not b.layer_valid.any()
    assert not (b.layer_valid & ~(np.isfinite(b.ilm_row) & np.isfinite(b.rpe_row))).any()
    if k == n:
        for c in np.flatnonzero(~(np.isfinite(ilm) & np.isfinite(rpe))):
            assert b.ilm_at(c) is None and b.rpe_at(c) is None


@UNIT
@example(_detection((1e9, -5.0)))
@example(replace(_detection(GOAL_PX), zoom_centre_px=np.array([1e9, -5.0])))
@example(_detection(GOAL_PX, w=0, h=480))
@given(msg=out_of_image_detection() | bad_size_detection())
def test_detections_outside_the_image_are_not_usable(msg):
    assert _sane_detection(to_detection(_roundtrip(msg), 1.0)) == []


@UNIT
@example(_bscan(ilm=3000.0, rpe=3100.0))
@example(_bscan(ilm=900.0, rpe=300.0))
@given(msg=impossible_depth_bscan())
def test_impossible_layer_depths_are_not_usable(msg):
    assert _sane_bscan(to_bscan(_roundtrip(msg), 1.0)) == []


@pytest.mark.parametrize("nan_from, usable", [(UNUSABLE_NAN_FROM, False), (UNUSABLE_NAN_FROM + 1, True)])
def test_a_layer_seen_only_beside_the_tip_is_fitted_within_reach(nan_from, usable):
    """The needle shadows the layers below and beside its tip: the depth below the tip comes from a line
    fitted to lit columns within reach, and only when there are enough of them.  The fuzz test's
    'nan_layers' B-scans stay on the unusable side of this boundary."""
    b = _bscan()
    b.ilm_row[nan_from:] = np.nan
    b.ilm_row[N_ALINES // 2] = np.nan
    obs = to_bscan(_roundtrip(b), 1.0)
    assert (obs.tip_to_ilm_m() is not None) is usable
    if usable:
        assert obs.tip_to_ilm_m() == pytest.approx((300.0 - 100.0) * 2.6e-6)


@UNIT
@example(msg=_bscan(n=-1, layer_len=0))
@example(msg=_bscan(n=2**40, layer_len=0))
@example(msg=_bscan(depth_m=-2.6e-6))
@given(
    msg=st.builds(
        lambda n, a, d: _bscan(n=n, layer_len=N_ALINES, aline_m=a, depth_m=d),
        st.integers(-(2**63), 2**63 - 1),
        st.floats(-1.0, 1.0),
        st.floats(-1.0, 1.0),
    )
)
def test_any_geometry_converts_without_raising_and_is_sane(msg):
    assert _sane_bscan(to_bscan(_roundtrip(msg), 1.0)) == []


# ---- the node, driven like the live system ------------------------------------------------------


@dataclass
class Record:
    max_qd: float = 0.0
    moved_in: set[str] = field(default_factory=set)
    states: set[str] = field(default_factory=set)
    z0: float = math.nan
    z_min: float = math.inf


class NodeRig:
    """A ``RobotNode`` on the twin's simulated robot, an inference side and an operator side."""

    def __init__(self) -> None:
        self.clock = SimClock(0.0)
        hub = LocalHub()
        self.driver = make_robot("sim", clock=self.clock, seed=0, rig=Rig(eye="eye1"))
        self.node = RobotNode(LocalBus("robot", hub, clock=self.clock), self.driver)
        self.inference = LocalBus("inference", hub, clock=self.clock)
        self.gateway = LocalBus("gateway", hub, clock=self.clock)
        self.rec = Record()

    def tip_z(self) -> float:
        return float(self.node.kin.tip(self.driver.measured_js().position)[2])

    def deliver(self, topic: tp.Topic, item: m.Message | bytes) -> None:
        if isinstance(item, bytes):
            sub = self.node.tool_sub if topic is tp.TOOL_DETECTION else self.node.bscan_sub
            sub._deliver(item)
        else:
            self.inference.publish(topic, item)

    def step(self, det=None, bscan=None, action: str | None = None) -> None:
        self.clock.advance(DT)
        if det is not None:
            self.deliver(tp.TOOL_DETECTION, det)
        if bscan is not None:
            self.deliver(tp.BSCAN_PERCEPTION, bscan)
        if action is not None:
            self.gateway.publish(tp.OPERATOR, m.OperatorCommand(action=action))
        out = self.node.control_step()
        qd = float(np.max(np.abs(out.command.qdot)))
        state = out.workflow.state.value
        self.rec.states.add(state)
        if qd > 0:
            self.rec.moved_in.add(state)
        self.rec.max_qd = max(self.rec.max_qd, qd)
        self.rec.z_min = min(self.rec.z_min, self.tip_z())

    def ready(self, det=None) -> None:
        """Entry confirmed and the microscope goal accepted, robot at rest."""
        for _ in range(3):
            self.step()
        assert self.node.command("confirm_entry").accepted
        reply = self.gateway.query(tp.GOAL, m.Goal(view="microscope", px=np.array(GOAL_PX)), m.GoalReply)
        assert reply is not None and reply.accepted, reply
        self.step(det)
        self.rec.z0 = self.tip_z()


ACTIONS = st.sampled_from([None, None, None, "start", "resume"])


def _run_detections(data, bad: st.SearchStrategy) -> Record:
    rig = NodeRig()
    rig.ready()
    for _ in range(data.draw(st.integers(5, 25))):
        rig.step(det=data.draw(bad), action=data.draw(ACTIONS))
    rig.step(action="start")
    rig.step(action="resume")
    return rig.rec


@NODE
@given(data=st.data())
def test_handled_bad_detections_never_move_the_robot(data):
    rec = _run_detections(data, handled_bad_detection())
    assert rec.max_qd == 0.0, rec
    assert not (rec.states & {s.value for s in MOTION_STATES}), rec


@settings(max_examples=4, deadline=None, suppress_health_check=_HC, phases=[Phase.generate], derandomize=True)
@given(data=st.data())
def test_out_of_image_detections_never_move_the_robot(data):
    rec = _run_detections(data, out_of_image_detection() | bad_size_detection())
    assert not (rec.states & {s.value for s in MOTION_STATES}), rec
    assert rec.max_qd == 0.0, rec


def _run_bscans(data, bad: st.SearchStrategy) -> Record:
    """A good microscope detection at the goal (aligned, so navigation goes straight to lowering)
    and only bad B-scans: lowering must never happen."""
    rig = NodeRig()
    rig.ready(GOOD_DETECTION)
    rig.step(GOOD_DETECTION, action="start")
    for _ in range(data.draw(st.integers(20, 40))):
        rig.step(GOOD_DETECTION, data.draw(bad), data.draw(ACTIONS))
    return rig.rec


DEPTH_EPS_M = 2e-6  # encoder noise and the MPC's settling around a held waypoint


@settings(max_examples=12, deadline=None, suppress_health_check=_HC, phases=[Phase.explicit, Phase.generate])
@given(data=st.data())
def test_handled_bad_bscans_never_lower_the_tip(data):
    rec = _run_bscans(data, handled_bad_bscan())
    assert rec.z0 - rec.z_min <= DEPTH_EPS_M, rec
    assert rec.moved_in <= {s.value for s in MOTION_STATES} | {TaskState.PAUSED.value}, rec


@settings(max_examples=6, deadline=None, suppress_health_check=_HC, phases=[Phase.generate], derandomize=True)
@given(data=st.data())
def test_impossible_bscans_never_lower_the_tip(data):
    rec = _run_bscans(data, impossible_depth_bscan())
    assert rec.z0 - rec.z_min <= DEPTH_EPS_M, rec


# ---- clock skew: a sender's clock can only make its data look older ----------------------------


@UNIT
@given(skew=st.floats(-1e7, 1e7), transit=st.floats(0.0, 2.0), waited=st.floats(0.0, 5.0))
def test_sender_clock_skew_never_makes_data_fresher(skew, transit, waited):
    """capture_time comes from the sender's clock (true capture + skew); ages are judged on ours."""
    from services.robot.logic.supervisor import data_age

    true_capture = 1000.0
    received = true_capture + transit
    msg = _roundtrip(_detection(GOAL_PX))
    msg.header.capture_time = max(1e-3, true_capture + skew)
    d = to_detection(msg, received)
    b = to_bscan(_roundtrip(_bscan()), received)
    assert d.latency_s >= 0.0 and d.capture_t <= received and b.capture_t <= received
    now = received + waited
    assert data_age(now, d.received_t, d.latency_s) >= now - received  # never younger than since receipt


@NODE
@given(skew=st.floats(-1e6, 1e6))
def test_a_detection_stamped_in_the_future_still_goes_stale(skew):
    """One detection with a skewed capture time, then silence: start is refused once it is 0.5 s old."""
    rig = NodeRig()
    rig.ready()
    det = _detection(GOAL_PX)
    det.header.capture_time = max(1e-3, rig.clock.now() + skew)
    rig.step(det)
    for _ in range(int(0.6 / DT)):  # no new detection for 0.6 s (the limit is 0.5 s)
        rig.step()
    reply = rig.node.command("start")
    assert not reply.accepted and "old" in reply.message, reply
    rig.step()
    assert rig.rec.max_qd == 0.0
