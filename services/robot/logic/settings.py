"""Parameters of the robot logic, with the paper's values as defaults.

Plain frozen dataclasses (no I/O): the service shell builds them from its pydantic settings and
the simulation from its campaign files.  SI units throughout; the few pixel quantities carry
``px`` in their names.  Paper values: Broyden step ``beta = 0.5``, Jacobian updates only after
more than 8 px of tip motion in the image and 20 µm of robot motion, realignment above 1 px of
pixel error, a 30 µm safety offset above the ILM.  The rest are this project's choices, tuned on
the kinematic plant in ``eyesurg.sim.plant`` (50 Hz, horizon 20, Clarabel).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from shared.goals import GOAL_AXIS_TOL_M, GOAL_MIN_ABOVE_RPE_M
from shared.trust import MIN_CONFIDENCE


@dataclass(frozen=True)
class ServoSettings:
    """2D visual servoing with an online (Broyden) image Jacobian."""

    beta: float = 0.5  # Broyden step size (paper)
    update_min_px: float = 8.0  # update only after more tip motion in the image than this (paper)
    update_min_m: float = 20e-6  # ... and more robot XY motion than this (paper)
    # Initial image Jacobian (px per m of tool-tip XY motion): any non-singular matrix (paper).
    j0_px_per_m: tuple[tuple[float, float], tuple[float, float]] = ((1.0, 0.0), (0.0, 1.0))
    servo_gain: float = 0.8  # fraction of the estimated correction taken per waypoint update
    max_step_m: float = 300e-6  # longest XY waypoint step (bounds exploration with a poor Jacobian)
    max_condition: float = 1e9  # a Broyden update that leaves the Jacobian worse than this is refused


@dataclass(frozen=True)
class NavigationSettings:
    """Navigation above the retina: align in XY, lower along -Z in steps, repeat."""

    align_px: float = 1.0  # aligned when the microscope pixel error is at most this (paper)
    realign_px: float = 1.0  # while lowering, realign when the error exceeds this (paper)
    # Hysteresis: a realignment runs until the error is at most realign_px - this, so a tip that
    # sits at the 1 px trigger (detection noise, each lowering step shifting it a little in the
    # tilted view) does not flip between aligning and lowering every detection.  0: the paper's
    # single threshold.
    realign_hysteresis_px: float = 0.5
    hover_m: float = 30e-6  # stop this far above the ILM point below the tip (paper)
    depth_tol_m: float = 5e-6  # accepted error on the hover distance
    # Waiting for the B-scan goal, the tip follows the retina's motion at hover_m above the ILM
    # (workflow_hover), moving when the predicted error exceeds hover_track_tol_m.
    hover_track: bool = True
    hover_track_tol_m: float = 3e-6
    lower_step_m: float = 100e-6  # largest single lowering step along -Z
    reach_tol_m: float = 3e-6  # a waypoint counts as reached within this distance ...
    settle_speed_m_s: float = 20e-6  # ... and below this tip speed
    # While aligning in XY the tip may not sink more than this below its waypoint's height: the MPC
    # pivots the needle about the RCM, and without a floor its tracking transient dipped the tip ~3 µm.
    align_floor_m: float = 1e-6
    # Recover instead of pause: when the microscope view loses the needle (glare, defocus, a false detection
    # refused), back off along the needle's axis by recover_backoff_m and look again for recover_timeout_s
    # before asking the operator; at most max_recoveries times per trial.
    recover_backoff_m: float = 100e-6
    recover_timeout_s: float = 2.0
    max_recoveries: int = 2
    # ... and, once backed off, move back in XY (rising a little, never lower) to where the tip was when
    # the microscope last saw it with at least recover_retrace_confidence: the network saw the needle there, and a
    # needle lost over a bright feature (the optic disc, a glare) stays lost under a back-off along its axis.
    # Only where that lies between recover_retrace_min_m and recover_retrace_max_m from where the needle was lost;
    # it adds up to recover_retrace_s to the time the recovery may take.
    recover_retrace: bool = True
    recover_retrace_confidence: float = 0.8
    recover_retrace_min_m: float = 50e-6
    recover_retrace_max_m: float = 1.5e-3
    recover_retrace_s: float = 2.0
    # The retrace, and each search leg, rises at least this much per metre of XY: a level lateral move dips the
    # tip by pivoting about the RCM (3 % of its speed), and without a B-scan showing the tip the supervisor stops
    # any motion deeper along the beam.
    recover_retrace_rise: float = 0.1
    # Look around instead of refusing: a start pressed while the microscope does not see the tip (a glare or a
    # reflection over it at the start pose) is accepted and visits each of search_offsets_m (robot XY from the
    # start), holding search_look_s at each, until a trusted detection arrives; none from any of them pauses.
    # Every point lies search_rise times its XY distance from the start above the start height: steeper
    # than the retina under the needle (the bowl's slope near the posterior pole), so no point nears tissue.
    start_search: bool = True
    search_offsets_m: tuple[tuple[float, float], ...] = (
        (200e-6, 0.0),
        (0.0, 200e-6),
        (-200e-6, 0.0),
        (0.0, -200e-6),
        (300e-6, 300e-6),
        (-300e-6, 300e-6),
        (-300e-6, -300e-6),
        (300e-6, -300e-6),
    )
    search_rise: float = 0.3
    search_look_s: float = 0.8
    search_leg_s: float = 3.0  # a leg that has not ended by then is taken as ended (held where the tip is)


@dataclass(frozen=True)
class InsertionSettings:
    # A B-scan goal must lie this close to the needle's axis and at least this far above the segmented
    # RPE (shared.goals: the rules the gateway checks too, and why).
    goal_axis_tol_m: float = GOAL_AXIS_TOL_M
    goal_min_above_rpe_m: float = GOAL_MIN_ABOVE_RPE_M
    reach_tol_m: float = 3e-6  # insertion counts as done within this distance of the end point
    # Breathing lifts the retina by tens of µm under an inserting needle.  While the tip (by the latest
    # trusted B-scan, carried forward by the motion since) is within rpe_hold_m of the RPE, the insertion
    # holds still - before the supervisor's depth guard (rpe_margin_m plus two cycles of motion) stops it
    # - and goes on once the tip is rpe_hold_hysteresis_m further away; held rpe_hold_max_s (longer than
    # a breath), it pauses for the operator.
    rpe_hold_m: float = 14e-6
    rpe_hold_hysteresis_m: float = 4e-6
    # Tissue closer than this to the tip (by the clearance predicted now) makes the needle back off along its
    # axis to rpe_hold_m + rpe_hold_hysteresis_m, while inserting or holding for the injection.
    rpe_backoff_m: float = 12e-6
    rpe_hold_max_s: float = 6.0
    retract_clearance_m: float = 500e-6  # retract this much beyond the insertion start point
    # With nothing inserted, a retraction goes min_retract_m along the axis, or less where the tip then stands
    # min_retract_m above the ILM (by a trusted B-scan at most retract_ilm_age_s old; breathing moves the retina
    # tens of µm): from high above the retina it would rise out of the OCT's depth range.
    min_retract_m: float = 500e-6
    retract_ilm_age_s: float = 30.0


@dataclass(frozen=True)
class PerceptionSettings:
    """When the workflow trusts detections; below this it pauses and asks the operator."""

    # The networks' confidence is the probability mass at the peak (shared.trust): below it inference
    # reports "not visible", so the workflow trusts exactly what perception vouches for.
    min_confidence: float = MIN_CONFIDENCE
    detection_stale_s: float = 0.5  # microscope detections older than this are 'lost'
    bscan_stale_s: float = 0.5  # B-scan perceptions older than this are 'lost'
    # ... unless the tip is still far from the retina: then the last trusted B-scan, carried forward by
    # the robot's own motion, bounds the depth for longer (the plane lags a fast lateral move).
    # More than the supervisor's far_clearance_m (300 µm), whose clearance also counts two cycles of the
    # commanded motion: between the two the workflow already holds as near the retina, so the supervisor
    # never has to stop a step the workflow took for a far one.
    far_clearance_m: float = 350e-6
    bscan_far_stale_s: float = 1.5
    # No B-scan perception at all (trusted or not) for this long: the stream is gone, navigation pauses.
    bscan_stream_lost_s: float = 1.5
    # While inserting, one B-scan in which the net missed the needle is no reason to stop; missed
    # B-scans spanning this long after the last trusted one are (by capture time, so the pipeline's
    # latency is bounded by bscan_stale_s alone; the supervisor's depth guard judges every deeper step).
    insert_stale_s: float = 0.25
    # A late perception is not yet a reason to ask the operator: once the trusted one is older than
    # hold_late_s the motion holds still where it is (before the supervisor's 0.5 s limits, so it never has
    # to stop a motion) and waits for a fresh one; it pauses for the operator once that perception is
    # late_pause_s old.  For microscope detections only when nothing newer came at all (a slow pipeline);
    # for B-scans also when newer ones lost the needle (standing still lets the plane catch up with it).
    hold_late_s: float = 0.4
    late_pause_s: float = 1.5
    # Far from the retina a B-scan that lost the needle (the plane lags a fast lateral move) is good for
    # bscan_far_stale_s; the motion keeps going until far_hold_s and then holds still.  Once the needle
    # stands still the plane needs ~0.6 s to show it again live (detection ~0.2 s, a B-scan, its
    # inference ~0.3 s): holding from 0.6 s leaves that time before late_pause_s, where a hold from
    # 1.0 s would leave only 0.5 s and the motion would pause.
    far_hold_s: float = 0.6
    # A needle that was far from the retina when it began holding still, and has not moved since, waits up to
    # far_search_s for the scan plane to show it again before pausing: standing still needs no B-scan (the
    # supervisor judges only deeper steps), and the motion goes on only once a fresh one shows the needle.
    # Live, a plane that lost the needle during a fast lateral move took 1-3 s to find it again.
    far_search_s: float = 4.0


@dataclass(frozen=True)
class MotionCheckSettings:
    """When a microscope detection contradicts the robot's own motion (``motion_check``).

    Between two detections the tip can move in the image by at most ``motion_factor`` times the largest
    image scale (the nominal one at the reported zoom, or the image Jacobian's largest singular value) times
    the robot's XY motion, plus ``floor_px`` (the network's error) and ``drift_px_s`` per second since the
    reference (the eye drifts under a still needle).  The bound holds for any camera rotation or mirroring.
    """

    enabled: bool = True
    floor_px: float = 15.0
    motion_factor: float = 3.0
    drift_px_s: float = 40.0
    nominal_px_per_m: float = 1.0 / 13.6e-6  # the paper's microscope conversion factor at the nominal zoom
    # A run of this many rejected detections that agree with each other (the same bound, chained) is the
    # needle seen anew, not a false one: it becomes the reference.  Alternating true and false ones never are.
    reacquire_frames: int = 4
    # ... unless the run stood still while the robot moved the needle: over the run the tip must move in the image
    # by at least run_motion_ratio of the robot's XY motion at the nominal scale, once that exceeds
    # run_motion_min_px.  A needle moves with the robot at any camera rotation or mirroring; a glare, a vessel or
    # the optic disc's rim stays where it is.
    run_motion_ratio: float = 0.3
    run_motion_min_px: float = 8.0
    static_memory_s: float = 10.0  # such a spot is no needle for this long


@dataclass(frozen=True)
class WorkflowSettings:
    navigation: NavigationSettings = field(default_factory=NavigationSettings)
    insertion: InsertionSettings = field(default_factory=InsertionSettings)
    perception: PerceptionSettings = field(default_factory=PerceptionSettings)
    motion_check: MotionCheckSettings = field(default_factory=MotionCheckSettings)
    servo: ServoSettings = field(default_factory=ServoSettings)
    auto_start: bool = False  # start a phase as soon as its goal is accepted (no 'start' needed)
    # At 'confirm entry' the sclera point is this far behind the tip along the shaft (the twin's
    # start pose has the needle 10 mm through the sclera; a lab sets its own procedure's value).
    entry_offset_m: float = 0.010
    history_s: float = 2.0  # robot pose history kept to pair detections with the pose at capture
    microscope_size_px: tuple[int, int] = (640, 480)  # (width, height) until a detection says


@dataclass(frozen=True)
class MPCSettings:
    """Linear time-varying MPC over the tool-tip pose (see ``mpc`` for the formulation)."""

    rate_hz: float = 50.0
    horizon: int = 20
    # Tool-frame bounds (tool x, y lateral; z along the tool axis).
    v_lateral_max_m_s: float = 1.0e-3
    v_axial_max_m_s: float = 1.0e-3
    insert_speed_m_s: float = 0.25e-3  # axial bound while inserting or retracting
    w_max_rad_s: float = 0.15
    a_max_m_s2: float = 5e-3
    alpha_max_rad_s2: float = 0.5
    rcm_contraction: float = 0.7  # RCM error at step k is constrained to contraction**k times now
    line_contraction: float = 0.7  # same for the tip's distance from the insertion line
    # Cost weights, in the QP's internal units (mm, mm/s, rad, rad/s).
    w_position: float = 50.0
    w_terminal: float = 500.0
    w_direction: float = 10.0  # used only without an RCM (then nothing else fixes the direction)
    w_v: float = 0.05
    w_w: float = 1.0
    w_dv: float = 5.0
    w_dw: float = 20.0
    w_slack_linear: float = 1e4
    w_slack_quadratic: float = 1e6
    w_elastic: float = 1e9  # on the RCM / line equality residuals (per mm^2): exact when feasible
    joint_limit_steps: int | None = None  # joint velocity limits on the first n steps (None: all)
    delay_steps: int = 1  # commands in flight before the next one takes effect
    max_fallback_steps: int = 3  # shifted previous plan used this many cycles, then stop
    solve_time_limit_s: float | None = None  # Clarabel time limit (real-time shells set ~0.8/rate)
    static_regularization: float = 1e-7
    # Clarabel's iterative refinement of each Newton step: the interior-point iterations correct the
    # regularised steps anyway and the termination tolerances are checked on the true residuals, so
    # it only buys fewer iterations on ill-conditioned problems, at about a third of the solve time.
    iterative_refinement: bool = False
    max_iter: int = 60
    # Clarabel's duality-gap and feasibility tolerances (its defaults).  1e-6 saves one interior-point
    # iteration, but `bench/bench_mpc.py` (horizon 20, 2-core AMD EPYC) then ends a 200 µm insertion 1.7 µm
    # from its end point instead of 0.2 µm, and a 2 mm move 1.1 µm instead of 0.1 µm.
    solver_tolerance: float = 1e-8

    def __post_init__(self) -> None:
        if not 1.0 < self.rate_hz <= 1000.0:
            raise ValueError(f"rate_hz must be in (1, 1000] Hz, not {self.rate_hz}")
        if self.horizon < 1:
            raise ValueError(f"horizon must be at least 1 step, not {self.horizon}")

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz


@dataclass(frozen=True)
class SupervisorSettings:
    """Independent safety limits, checked every control cycle."""

    rate_hz: float = 50.0
    qd_max: tuple[float, ...] | None = None  # None: the robot model's qd_max
    qdd_max: tuple[float, ...] = (0.02, 0.02, 0.02, 1.0, 1.0)  # m/s^2, rad/s^2
    tip_speed_max_m_s: float = 2e-3
    rcm_error_max_m: float = 50e-6
    rpe_margin_m: float = 10e-6  # the tip must stay at least this far above the RPE
    goal_margin_m: float = 30e-6  # ... and never more than this below the subretinal goal
    ilm_margin_m: float = 5e-6  # ... and this far above the ILM while not inserting
    beam_direction: tuple[float, float, float] = (0.0, 0.0, -1.0)  # OCT depth axis, robot frame
    deeper_speed_eps_m_s: float = 1e-6  # slower than this along the beam is 'not deeper'
    detection_stale_s: float = 0.5
    bscan_stale_s: float = 0.5
    # Far from tissue (clearance, carried forward by the kinematics, of at least far_clearance_m) a
    # B-scan up to far_stale_s old still licenses moving deeper: the retina does not rise hundreds
    # of µm in a second.  Must stay below history_s (the motion since the B-scan must be known).
    far_clearance_m: float = 300e-6
    far_stale_s: float = 1.5
    command_timeout_s: float = 0.1
    robot_state_timeout_s: float = 0.1
    max_fallback_steps: int = 3  # plans older than this many cycles stop the robot
    history_s: float = 2.0

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz


@dataclass(frozen=True)
class AssistSettings:
    """The robot-assisted (cooperative, steady-hand) baseline with a simulated operator.

    The human-model values are tuned on the twin (eye motion on, 15 trials over eye1-3,
    truth-based perception stand-in: ``tests/robot/test_robot_twin.py``) so the baseline lands
    where the paper's robot-assisted trials did: 2D navigation error 59 ± 24 µm (paper 59 ± 19),
    insertion ADE / FDE 90 ± 26 / 141 ± 51 µm with the harness's metric ("hundreds of µm"); on 15
    other seeds 52 ± 23 µm and 86 ± 31 / 129 ± 60 µm.  What
    each value stands for: a visuomotor reaction time of 0.2 s; a hand-eye rotation error of
    0.15 rad in the operator's prior image-to-hand mapping (refined from what they see); a
    constant misjudgement of where the glass tip is (2 px per axis) on top of 1 px of
    localisation noise, and contentment within 3 px; a reduced foot-pedal gain (0.6) for the fine
    work, which scales the freehand tremor reaching the tool (~9 µm at the tip); and a pushing-
    direction error of 0.25-0.75 rad during insertion: the needle's elevation cannot be seen in
    the top-down view and the B-scan shows it through 2:1 anisotropic pixels (a 50° needle looks
    68° steep), so the push deviates from the axis while the depth is controlled on the B-scan.
    """

    tremor_amplitude_m: float = 180e-6  # freehand physiological tremor amplitude (paper's ~180 µm)
    tremor_freqs_hz: tuple[float, ...] = (8.0, 9.7, 11.3)
    drift_amplitude_m: float = 40e-6  # slow involuntary drift (< 1 Hz)
    drift_freqs_hz: tuple[float, ...] = (0.31, 0.57, 0.83)
    contact_stiffness_n_m: float = 250.0  # hand-handle coupling
    admittance_m_s_n: float = 0.02  # robot velocity per handle force at full pedal
    pedal_gain: float = 0.6  # foot pedal, 0..1, scales the admittance (reduced for fine work)
    reaction_time_s: float = 0.2  # visuomotor delay: the operator acts on what they saw this long ago
    human_gain_1_s: float = 2.0  # proportional gain of the operator's visual correction
    hand_relax_s: float = 0.3  # the hand's push relaxes onto a tool that does not follow (time constant)
    human_max_speed_m_s: float = 0.8e-3
    human_insert_speed_m_s: float = 0.3e-3
    perception_noise_px: float = 1.0  # operator's tip-localisation noise in either view, per look
    perception_bias_px: float = 2.0  # per-operator constant error of where they see the microscope tip
    accept_px: float = 3.0  # operator stops correcting XY below this error
    accept_depth_m: float = 10e-6  # ... and depth below this error
    image_rotation_error_rad: float = 0.15  # operator's mental image-to-robot mapping error
    image_scale_px_per_m: float = 1.0 / 13.6e-6  # operator's belief of the microscope scale
    axis_error_rad: float = 0.5  # operator's pushing-direction error during insertion (size 0.5-1.5 x)
    rcm_gain_1_s: float = 5.0  # virtual RCM correction of the cooperative controller
    seed: int = 0


@dataclass(frozen=True)
class RobotSettings:
    """Everything the robot logic needs, in one object."""

    workflow: WorkflowSettings = field(default_factory=WorkflowSettings)
    mpc: MPCSettings = field(default_factory=MPCSettings)
    supervisor: SupervisorSettings = field(default_factory=SupervisorSettings)
    assist: AssistSettings = field(default_factory=AssistSettings)

    def __post_init__(self) -> None:
        wf, sup = self.workflow.perception.far_clearance_m, self.supervisor.far_clearance_m
        if wf < sup:
            raise ValueError(
                f"workflow.perception.far_clearance_m ({wf * 1e6:.0f} µm) must not be below "
                f"supervisor.far_clearance_m ({sup * 1e6:.0f} µm): the workflow would move on "
                "where the supervisor stops it"
            )
        wf_stale, sup_stale = self.workflow.perception.bscan_far_stale_s, self.supervisor.far_stale_s
        if wf_stale > sup_stale:
            raise ValueError(
                f"workflow.perception.bscan_far_stale_s ({wf_stale:.2f} s) must not exceed supervisor.far_stale_s "
                f"({sup_stale:.2f} s): the workflow would move on, far from the retina, by a B-scan the supervisor "
                "no longer accepts as far"
            )
        hold, margin = self.workflow.insertion.rpe_hold_m, self.supervisor.rpe_margin_m
        if hold <= margin:
            raise ValueError(
                f"workflow.insertion.rpe_hold_m ({hold * 1e6:.0f} µm) must exceed supervisor.rpe_margin_m "
                f"({margin * 1e6:.0f} µm): the insertion would hold only after the supervisor stopped it"
            )
        backoff = self.workflow.insertion.rpe_backoff_m
        if not margin < backoff <= hold:
            raise ValueError(
                f"workflow.insertion.rpe_backoff_m ({backoff * 1e6:.0f} µm) must lie above supervisor.rpe_margin_m "
                f"({margin * 1e6:.0f} µm) and not above rpe_hold_m ({hold * 1e6:.0f} µm)"
            )
