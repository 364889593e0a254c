# Overlay for hosts whose kernel groups real-time scheduling by cgroup (cgroup v1 with
# CONFIG_RT_GROUP_SCHED: /sys/fs/cgroup/cpu/cpu.rt_runtime_us exists): there a container gets no
# real-time budget unless the Docker daemon has one to give (`dockerd --cpu-rt-runtime=950000`, or
# "cpu-rt-runtime": 950000 in /etc/docker/daemon.json), and the robot container asks for part of it.
# Without it the robot service still starts and logs that its real-time priority was refused.  On
# cgroup v2 hosts CAP_SYS_NICE (docker-compose.yml) is all the robot needs.
#
#   docker compose -f docker-compose.yml -f deploy/compose.realtime.yml up
services:
  robot:
    cpu_rt_runtime: 400000  # µs of every 1 s period for real-time threads (the control loop needs ~5 %)
