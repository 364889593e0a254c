# The lab deployment: a Zenoh router plus the five services (robot, OCT, camera, inference, gateway), one image.
#   all on one machine:           docker compose --profile all up
#   the paper's three computers:  robot computer  -> docker compose --profile robot-host up
#                                 OCT computer    -> docker compose --profile oct-host up
#                                 GPU workstation -> docker compose --profile gpu-host up
# On separate machines set ZENOH_ROUTER=tcp/<router-host>:7447 on the hosts without the router
# (the router runs with the robot profile).
x-service: &service
  image: eyesurg:latest
  build: {context: ., dockerfile: deploy/Dockerfile}
  restart: unless-stopped
  environment: &env
    EYESURG_ZENOH__CONNECT: '["${ZENOH_ROUTER:-tcp/zenohd:7447}"]'
  depends_on:
    zenohd: {condition: service_started, required: false}
  volumes:
    - ./calibration:/app/calibration

services:
  zenohd:
    image: eclipse/zenoh:1.10.2
    profiles: [all, robot-host]
    restart: unless-stopped
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ./deploy/zenoh/router.json5:/etc/zenoh/router.json5:ro
    ports: ["7447:7447"]
    healthcheck:
      test: ["CMD-SHELL", "test -e /proc/1/status"]
      interval: 10s
      timeout: 3s
      retries: 3

  robot:
    <<: *service
    profiles: [all, robot-host]
    command: ["robot", "--config", "deploy/hosts/robot.yaml"]
    healthcheck:
      test: ["CMD", "eyesurg", "health", "robot"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 20s

  oct:
    <<: *service
    profiles: [all, oct-host]
    command: ["oct", "--config", "deploy/hosts/oct.yaml"]
    healthcheck:
      test: ["CMD", "eyesurg", "health", "oct"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 20s

  camera:
    <<: *service
    profiles: [all, oct-host]
    command: ["camera", "--config", "deploy/hosts/camera.yaml"]
    healthcheck:
      test: ["CMD", "eyesurg", "health", "camera"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 20s

  inference:
    <<: *service
    profiles: [all, gpu-host]
    command: ["inference", "--config", "deploy/hosts/inference.yaml"]
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
    healthcheck:
      test: ["CMD", "eyesurg", "health", "inference"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 60s

  gateway:
    <<: *service
    profiles: [all, gpu-host]
    command: ["gateway", "--config", "deploy/hosts/gateway.yaml"]
    environment:
      <<: *env
      EYESURG_OPERATOR_TOKEN: ${EYESURG_OPERATOR_TOKEN:-}  # empty: the gateway generates one and logs it
    ports: ["8000:8000"]
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz')"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 20s
