# OCT computer: OCT acquisition (galvo scanner, tool tracking, volumes).  The camera runs here
# unless the GPU host hosts it (camera_enabled: false here, true in inference.yaml).
rig: rig0
zenoh: {mode: client, connect: ["tcp/zenohd:7447"], config_file: deploy/zenoh/oct-host.json5}
camera_enabled: true
# Parallax correction of the tool-tracking scan: the microscope camera's centre of projection above the
# focal plane (about the objective's working distance; 0.15 m is the twin's camera) and, if it is not
# the image centre, its principal point in px.  Null (the default) leaves it off; see
# services/oct/settings.py for why it is not on yet.
planner: {camera_distance_m: null, camera_principal_px: null}
