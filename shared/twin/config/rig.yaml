# The simulated rig (see shared/twin/config.py for every field and its meaning).
# Defaults are close to the paper's set-up: 13.6 um/px microscope, 100 kHz OCT with 2.6 um x 5.3 um
# pixels, 512 A-lines x 1024 depth, 13.6 um between C-scan slices, 30 um pipette tip.
# Camera yaw/tilt/offset and the galvo's mapping are rig-specific and unknown to the steering code.
start_q: [0.0, 0.0, 0.0, 0.0, 0.0]   # [x, y, z, roll, tilt]; tip 1.5 mm above the retina
start_height_m: 1.5e-3
rcm_back_m: 10.0e-3                  # sclera entry point on the needle axis, 10 mm behind the tip
robot:
  latency_s: 0.004
  servo_tau_s: 0.010
  encoder_res_m: 1.0e-6
  encoder_res_rad: 1.0e-5
  watchdog_s: 0.25
  substep_s: 0.001
camera:
  width: 640
  height: 480
  rate_hz: 30.0
  exposure_s: 0.008
  pixel_size_m: 13.6e-6
  working_distance_m: 0.15
  yaw_deg: 23.0
  tilt_deg: 3.0
  tilt_azimuth_deg: 55.0
  offset_m: [3.5e-4, -2.5e-4]
  principal_offset_px: [4.0, -3.0]
  k1: -0.03
  k2: 0.0
  closed_eye_k1: -0.14
  closed_eye_k2: 0.04
  closed_eye_mag: 0.85
  defocus_px_per_mm: 3.0
  noise_sigma: 3.0
  vignetting: 0.35
  magnification: 1.0
galvo:
  scale_m_per_v: 1.0e-3
  angle_deg: -31.0
  skew: 0.03
  aspect: 1.02
  offset_m: [2.1e-4, -1.4e-4]
  cubic: 0.004
  v_min: [-5.0, -5.0]
  v_max: [5.0, 5.0]
  tau_s: 1.2e-4
  flyback_s: 5.0e-4
oct:
  aline_rate_hz: 100000.0
  n_alines: 512
  n_depth: 1024
  depth_spacing_m: 2.6e-6
  default_scan_length_m: 2.7136e-3
  zero_delay_above_focus_m: 1.8e-3
  falloff_db_per_mm: 2.5
  in_plane_tol_m: 25.0e-6
  tip_visible_gap_m: 25.0e-6
  cscan_spacing_m: 13.6e-6
needle:
  tip_radius_m: 15.0e-6
  taper: 0.08
  max_radius_m: 0.45e-3
eye_motion:
  breathing_amp_m: 30.0e-6
  breathing_hz: 0.25
  drift_amp_m: 120.0e-6
