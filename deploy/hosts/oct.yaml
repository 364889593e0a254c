# OCT computer: OCT acquisition (galvo scanner, tool tracking, volumes).  The microscope camera is its
# own service (camera.yaml), placed on this host or the GPU host by the compose profiles.
rig: rig0
zenoh: {mode: client, connect: ["tcp/zenohd:7447"], config_file: deploy/zenoh/oct-host.json5}
# Parallax correction of the tool-tracking scan: the microscope camera's centre of projection above the
# focal plane (about the objective's working distance; 0.15 m is the twin's camera) and, if it is not
# the image centre, its principal point in px.  Null (the default) leaves it off.
planner: {camera_distance_m: null, camera_principal_px: null}
