# Overlay for one machine: every container shares the router's IPC namespace (and so /dev/shm), and
# each Zenoh session turns shared memory on, so large messages (camera frames, B-scans) pass between
# the containers through shared memory instead of being copied through the router's TCP links, as
# they do between `eyesurg up`'s processes.  Not for the per-host profiles (no router to share with).
#
#   docker compose -f docker-compose.yml -f deploy/compose.shm.yml up
x-shm: &shm
  ipc: "service:router"
  environment:
    EYESURG_ZENOH__SHARED_MEMORY: "true"
services:
  router:
    ipc: shareable
    shm_size: 256m  # each session's pool is 16 MiB (Zenoh's default); Docker gives /dev/shm 64 MiB
  robot: *shm
  oct: *shm
  camera: *shm
  inference: *shm
  gateway: *shm
