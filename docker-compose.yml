# The lab deployment: a Zenoh router and the five services (robot, OCT, camera, inference, gateway),
# all from the one project image (`make images`, deploy/build-images.sh), against the twin by default.
#
#   all on one machine:           make images && docker compose up
#                                 (.env: COMPOSE_PROFILES=all, COMPOSE_FILE adds deploy/compose.shm.yml)
#   the paper's three computers:  each with COMPOSE_FILE=docker-compose.yml and EYESURG_HOST_SERVICES
#                                 robot computer  -> docker compose --profile robot-host up   (router, init)
#                                 OCT computer    -> docker compose --profile oct-host up
#                                 GPU workstation -> docker compose --profile gpu-host up
#   real time on cgroup v1:       -f deploy/compose.realtime.yml (and dockerd --cpu-rt-runtime)
#   a GPU for inference:          docker compose -f docker-compose.yml -f deploy/compose.gpu.yml up
#   no access control (dev only): docker compose -f docker-compose.yml -f deploy/compose.open.yml up
#
# Access control is on: the init service makes this deployment's credentials once (eyesurg/access.py),
# one named volume per container, so each holds only its own identity; the router enforces
# deploy/zenoh/acl/router.json5 and every service joins it in client mode as itself, so each message
# passes the router's checks.  The gateway requires the operator token; `docker compose logs gateway`
# shows the operator link with it.  On separate machines set ZENOH_ROUTER=tcp/<router-host>:7447 on
# the hosts without the router and copy each host's identities from the robot computer
# (deploy/identities.sh export/import).
name: eyesurg

x-image: &image
  image: eyesurg:${EYESURG_TAG:-0.1.0}
  pull_policy: never  # built here by `make images`; nothing is pulled from a registry
  restart: unless-stopped

x-depends: &depends
  init: {condition: service_completed_successfully, required: false}
  router: {condition: service_healthy, required: false}

x-env: &env
  EYESURG_ZENOH__CONNECT: '["${ZENOH_ROUTER:-tcp/zenohd:7447}"]'
  EYESURG_ZENOH__MODE: client
  EYESURG_LOG_LEVEL: ${EYESURG_LOG_LEVEL:-info}
  # The services sharing this machine's cores (eyesurg.hosts.thread_env gives each its share): all of
  # them by default; per host, e.g. EYESURG_HOST_SERVICES=inference,gateway on the GPU workstation.
  EYESURG_HOST_SERVICES: ${EYESURG_HOST_SERVICES:-robot,oct,camera,inference,gateway}

# One thread each for the light services (hosts.thread_env); inference takes the cores they leave.
x-one-thread: &one-thread
  EYESURG_THREADS: "1"
  OMP_NUM_THREADS: "1"
  MKL_NUM_THREADS: "1"
  OPENBLAS_NUM_THREADS: "1"

# Each check is a short Python process (eyesurg/health.py): every 30 s, so that on a small machine the
# checks do not take the CPU the services need; generous timeouts, since a loaded host starts it slowly.
x-health: &health
  interval: 30s
  timeout: 60s
  retries: 3
  start_period: 120s

services:
  # Makes the deployment's credentials and operator token on the first start; keeps them afterwards.
  init:
    <<: *image
    profiles: [all, robot-host]
    restart: "no"
    entrypoint: ["python", "-m", "eyesurg.access"]
    command: ["init", "/secrets"]
    volumes:
      - id-router:/secrets/router
      - id-robot:/secrets/robot
      - id-oct:/secrets/oct
      - id-camera:/secrets/camera
      - id-inference:/secrets/inference
      - id-gateway:/secrets/gateway
    healthcheck: {disable: true}

  # `eyesurg router`: a Zenoh session in router mode with the deployment's ACL.
  router:
    <<: *image
    profiles: [all, robot-host]
    depends_on:
      init: {condition: service_completed_successfully, required: false}
    command: ["router", "--listen", "tcp/0.0.0.0:7447", "--config", "/run/eyesurg/router.json5"]
    environment:
      EYESURG_ZENOH__CONNECT: '["tcp/127.0.0.1:7447"]'
      EYESURG_ZENOH__CONFIG_FILE: /run/eyesurg/observer.json5  # the healthcheck's identity
    volumes: ["id-router:/run/eyesurg:ro"]
    networks: {default: {aliases: [zenohd]}}
    ports: ["${ZENOH_PUBLISH:-7447}:7447"]
    healthcheck:
      <<: *health
      test: ["CMD", "eyesurg", "health", "router"]
      start_period: 30s

  robot:
    <<: *image
    profiles: [all, robot-host]
    depends_on: *depends
    command: ["robot", "--config", "deploy/hosts/robot.yaml"]
    cap_add: [SYS_NICE]  # realtime_priority (deploy/hosts/robot.yaml): FIFO where the host's cgroups allow it
    environment:
      <<: [*env, *one-thread]
      EYESURG_ZENOH__CONFIG_FILE: /run/eyesurg/robot.json5
    volumes: ["id-robot:/run/eyesurg:ro"]
    healthcheck:
      <<: *health
      test: ["CMD", "eyesurg", "health", "robot"]

  oct:
    <<: *image
    profiles: [all, oct-host]
    depends_on: *depends
    command: ["oct", "--config", "deploy/hosts/oct.yaml"]
    environment:
      <<: [*env, *one-thread]
      EYESURG_ZENOH__CONFIG_FILE: /run/eyesurg/oct.json5
      # The twin's B-scan rate cap (what `eyesurg up` sets on small machines; a real scanner has its own rate).
      EYESURG_SCANNER__OPTIONS: '{"max_rate_hz": ${TWIN_BSCAN_HZ:-20}}'
    cpu_shares: 256  # yields to robot control on a shared machine (hosts.NICENESS)
    volumes:
      - id-oct:/run/eyesurg:ro
      - calibration:/app/calibration  # the galvo calibration, kept across restarts and image updates
    healthcheck:
      <<: *health
      test: ["CMD", "eyesurg", "health", "oct"]

  camera:
    <<: *image
    profiles: [all, oct-host]
    depends_on: *depends
    command: ["camera", "--config", "deploy/hosts/camera.yaml"]
    environment:
      <<: [*env, *one-thread]
      EYESURG_ZENOH__CONFIG_FILE: /run/eyesurg/camera.json5
    cpu_shares: 256
    volumes: ["id-camera:/run/eyesurg:ro"]
    healthcheck:
      <<: *health
      test: ["CMD", "eyesurg", "health", "camera"]

  inference:
    <<: *image
    profiles: [all, gpu-host]
    depends_on: *depends
    command: ["inference", "--config", "deploy/hosts/inference.yaml"]
    environment:
      <<: *env
      EYESURG_ZENOH__CONFIG_FILE: /run/eyesurg/inference.json5
      # auto: the paper's networks (on a CPU, a student only where it passed its gate); student: the
      # lighter networks by choice, for a CPU too slow for the paper's (docs/perception.md)
      EYESURG_NETWORKS: ${EYESURG_NETWORKS:-auto}
    cpu_shares: 256
    volumes:
      - id-inference:/run/eyesurg:ro
      - cache:/var/cache/eyesurg  # the CPU path measured on this machine (services/inference/backend.py)
    healthcheck:
      <<: *health
      test: ["CMD", "eyesurg", "health", "inference"]
      start_period: 180s  # loading (and on a CPU, measuring) the networks

  gateway:
    <<: *image
    profiles: [all, gpu-host]
    depends_on: *depends
    command: ["gateway", "--config", "deploy/hosts/gateway.yaml"]
    environment:
      <<: [*env, *one-thread]
      EYESURG_ZENOH__CONFIG_FILE: /run/eyesurg/gateway.json5
      EYESURG_OPERATOR_TOKEN_FILE: /run/eyesurg/operator-token  # deploy/entrypoint.sh reads it
      EYESURG_UI_URL: http://127.0.0.1:${EYESURG_HTTP_PUBLISH:-8000}/
    cpu_shares: 512
    volumes: ["id-gateway:/run/eyesurg:ro"]
    ports: ["${EYESURG_HTTP_PUBLISH:-8000}:8000"]
    healthcheck:
      <<: *health
      test: ["CMD", "eyesurg", "health", "gateway"]

volumes:
  calibration:
  cache:
  id-router:
  id-robot:
  id-oct:
  id-camera:
  id-inference:
  id-gateway:
