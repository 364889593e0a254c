# GPU workstation: the three CNNs (and, in the paper's wiring, the microscope camera).
rig: rig0
zenoh: {mode: client, connect: ["tcp/zenohd:7447"], config_file: deploy/zenoh/gpu-host.json5}
device: auto
