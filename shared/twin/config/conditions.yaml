# Condition families for robustness campaigns (shared/twin/conditions.py; `eyesurg trials --conditions`).
# Values: a literal, {uniform: [lo, hi]} or {choice: [...]}; events fire after navigation starts.
families:
  default:
    description: the shipped rig and eyes, on seeds no shipped campaign uses
  unseen-eyes:
    description: eyes no network trained on (thickness, tilt, vessels, pigmentation drawn per eye)
    eye: unseen
  camera-rotated:
    description: the camera turned to any angle about its axis
    rig: {camera: {yaw_deg: {uniform: [0.0, 360.0]}}}
  camera-mirrored:
    description: a mirrored image (a beam-splitter port) at any rotation
    rig: {camera: {yaw_deg: {uniform: [0.0, 360.0]}, mirror: true}}
  zoom-start:
    description: a higher magnification from the start (calibrated there)
    rig: {camera: {magnification: {uniform: [1.2, 1.6]}}}
  zoom-step:
    description: the zoom turned in or out during navigation, reported by the camera
    events:
      - {kind: magnification, after_start_s: {uniform: [0.5, 4.0]}, factor: {choice: [0.75, 0.85, 1.2, 1.35]}}
  zoom-step-unreported:
    description: the zoom turned during navigation by a camera that does not report it
    rig: {camera: {report_magnification: false}}
    events:
      - {kind: magnification, after_start_s: {uniform: [0.5, 4.0]}, factor: {choice: [0.85, 1.2]}}
  breathing-strong:
    description: larger and faster breathing with an ocular pulse
    rig:
      eye_motion:
        breathing_amp_m: {uniform: [45.0e-6, 80.0e-6]}
        breathing_hz: {uniform: [0.3, 0.45]}
        heartbeat_amp_m: {uniform: [3.0e-6, 8.0e-6]}
        heartbeat_hz: {uniform: [1.0, 1.6]}
  breathing-change:
    description: the breathing deepens and quickens during navigation
    events:
      - {kind: breathing, after_start_s: {uniform: [1.0, 5.0]}, amp_m: {uniform: [45.0e-6, 70.0e-6]}, hz: {uniform: [0.3, 0.4]}}
  poor-images:
    description: more sensor noise and stronger vignetting in the microscope
    rig: {camera: {noise_sigma: {uniform: [4.5, 7.0]}, vignetting: {uniform: [0.4, 0.5]}}}
