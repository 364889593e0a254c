# Overlay: every Zenoh link on mutual TLS with access control (deploy/zenoh/tls/README.md).
# Each service authenticates with its own certificate (CN = its identity) and may publish only its
# own topics; the router refuses sessions without a certificate from the lab CA.
#
#   deploy/zenoh/tls/gen-certs.sh                 # once: the lab CA and one certificate per identity
#   chown -R 10001 deploy/zenoh/tls/certs          # the image's user (the keys are mode 600)
#   docker compose -f docker-compose.yml -f deploy/compose.tls.yml up
#
# On the paper's three computers, copy ca.pem and the host's own <name>.pem/.key into
# deploy/zenoh/tls/certs/ on that host (the router's key stays on the robot computer) and set
# ZENOH_ROUTER=tls/<router-host>:7447 where the router does not run; that name must be one of the
# router certificate's subjectAltNames (ROUTER_HOSTS when running gen-certs.sh).
x-tls-certs: &certs ./deploy/zenoh/tls/certs:/app/deploy/zenoh/tls/certs:ro

services:
  router:
    command: ["router", "--listen", "tls/0.0.0.0:7447", "--config", "deploy/zenoh/tls/router.json5"]
    environment:
      EYESURG_ZENOH__CONNECT: '["tls/localhost:7447"]'
      EYESURG_ZENOH__CONFIG_FILE: deploy/zenoh/tls/observer.json5
    volumes:
      - ./deploy/zenoh/tls/certs/ca.pem:/etc/zenoh/tls/ca.pem:ro
      - ./deploy/zenoh/tls/certs/router.pem:/etc/zenoh/tls/router.pem:ro
      - ./deploy/zenoh/tls/certs/router.key:/etc/zenoh/tls/router.key:ro
      - *certs

  robot:
    environment:
      EYESURG_ZENOH__CONNECT: '["${ZENOH_ROUTER:-tls/zenohd:7447}"]'
      EYESURG_ZENOH__CONFIG_FILE: deploy/zenoh/tls/robot.json5
    volumes:
      - *certs

  oct:
    environment:
      EYESURG_ZENOH__CONNECT: '["${ZENOH_ROUTER:-tls/zenohd:7447}"]'
      EYESURG_ZENOH__CONFIG_FILE: deploy/zenoh/tls/oct.json5
    volumes:
      - *certs

  camera:
    environment:
      EYESURG_ZENOH__CONNECT: '["${ZENOH_ROUTER:-tls/zenohd:7447}"]'
      EYESURG_ZENOH__CONFIG_FILE: deploy/zenoh/tls/camera.json5
    volumes:
      - *certs

  inference:
    environment:
      EYESURG_ZENOH__CONNECT: '["${ZENOH_ROUTER:-tls/zenohd:7447}"]'
      EYESURG_ZENOH__CONFIG_FILE: deploy/zenoh/tls/inference.json5
    volumes:
      - *certs

  gateway:
    environment:
      EYESURG_ZENOH__CONNECT: '["${ZENOH_ROUTER:-tls/zenohd:7447}"]'
      EYESURG_ZENOH__CONFIG_FILE: deploy/zenoh/tls/gateway.json5
    volumes:
      - *certs
