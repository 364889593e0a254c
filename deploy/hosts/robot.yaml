# Robot computer: robot control service with the lab's robot driver.
rig: rig0
zenoh: {mode: client, connect: ["tcp/zenohd:7447"], config_file: deploy/zenoh/robot-host.json5}
robot: {type: sim}
# The control loop under the real-time FIFO policy (its MPC has a real-time limit); the container needs
# CAP_SYS_NICE (docker-compose.yml), a bare process root or the capability, else it runs as usual.
realtime_priority: 10
