# Overlay: inference on an NVIDIA GPU (the paper's GPU workstation), from the CUDA build of the image.
#
#   TORCH=cu128 make images        # eyesurg:<version>-cu128: torch from the CUDA index (build argument TORCH)
#   docker compose -f docker-compose.yml -f deploy/compose.gpu.yml up
#
# Needs the NVIDIA container toolkit on the host.  Only the inference service uses the CUDA image;
# with `networks: auto` (deploy/hosts/inference.yaml) it runs the paper's networks on the GPU.
services:
  inference:
    image: eyesurg:${EYESURG_CUDA_TAG:-0.1.0-cu128}
    environment:
      EYESURG_DEVICE: cuda
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
