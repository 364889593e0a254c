# Overlay, development only: NO ACCESS CONTROL on the bus.  The router runs without authentication
# (deploy/zenoh/router.json5) and the services join it with their host's plain Zenoh settings, so
# any process that reaches the router's port can publish robot commands.  The gateway, bound beyond
# loopback, still makes its own operator token and prints it (`docker compose logs gateway`).
#
#   docker compose -f docker-compose.yml -f deploy/compose.open.yml up
services:
  router:
    command: ["router", "--listen", "tcp/0.0.0.0:7447", "--config", "deploy/zenoh/router.json5"]
    environment:
      EYESURG_ZENOH__CONFIG_FILE: deploy/zenoh/robot-host.json5
  robot:
    environment:
      EYESURG_ZENOH__CONFIG_FILE: deploy/zenoh/robot-host.json5
  oct:
    environment:
      EYESURG_ZENOH__CONFIG_FILE: deploy/zenoh/oct-host.json5
  camera:
    environment:
      EYESURG_ZENOH__CONFIG_FILE: deploy/zenoh/oct-host.json5
  inference:
    environment:
      EYESURG_ZENOH__CONFIG_FILE: deploy/zenoh/gpu-host.json5
  gateway:
    environment:
      EYESURG_ZENOH__CONFIG_FILE: deploy/zenoh/gpu-host.json5
      EYESURG_OPERATOR_TOKEN_FILE: ""
