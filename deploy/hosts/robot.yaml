# Robot computer: robot control service with the lab's robot driver.
rig: rig0
zenoh: {mode: client, connect: ["tcp/zenohd:7447"], config_file: deploy/zenoh/robot-host.json5}
robot: {type: sim}
