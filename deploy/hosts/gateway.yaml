# Operator UI on the GPU workstation.  Bound beyond loopback, commands need the operator token
# (EYESURG_OPERATOR_TOKEN); the e-stop never does.
rig: rig0
zenoh: {mode: client, connect: ["tcp/zenohd:7447"], config_file: deploy/zenoh/gpu-host.json5}
host: 0.0.0.0
