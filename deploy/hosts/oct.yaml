# OCT computer: OCT acquisition (galvo scanner, tool tracking, volumes).  The camera runs here
# unless the GPU host hosts it (camera_enabled: false here, true in inference.yaml).
rig: rig0
zenoh: {mode: client, connect: ["tcp/zenohd:7447"], config_file: deploy/zenoh/oct-host.json5}
camera_enabled: true
