# The microscope camera (on the OCT computer here; the paper hung it off the GPU workstation).
rig: rig0
zenoh: {mode: client, connect: ["tcp/zenohd:7447"], config_file: deploy/zenoh/oct-host.json5}
device: {type: sim}
