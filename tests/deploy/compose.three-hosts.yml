# Test overlay for the three-host form on one Docker engine: the hosts without the router reach it
# the way another computer would, through the router's published port on the host
# (ZENOH_ROUTER=tcp/host.docker.internal:<port>), each project on its own Docker network.
x-host: &host
  extra_hosts: ["host.docker.internal:host-gateway"]
services:
  oct: *host
  camera: *host
  inference: *host
  gateway: *host
