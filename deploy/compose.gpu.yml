# GPU learner: the learner image with PyPI's CUDA build of torch and one NVIDIA GPU reserved for
# the learner container (needs the NVIDIA driver and the NVIDIA Container Toolkit on the host).
#   docker compose -f docker-compose.yml -f docker-compose.override.yml -f deploy/compose.gpu.yml \
#       up -d --build
# (docker-compose.override.yml publishes the ports; with -f it is read only when named), or put
# COMPOSE_FILE=docker-compose.yml:docker-compose.override.yml:deploy/compose.gpu.yml in .env and
# use plain commands.
# The learner's --device auto picks the GPU; MINTRL_DEVICE=cuda makes a missing GPU an error.
services:
  learner:
    image: ${MINTRL_LEARNER_IMAGE_GPU:-mintrl-learner:cuda}
    build:
      args:
        TORCH_INDEX_URL: ${TORCH_INDEX_URL_GPU:-https://pypi.org/simple}
    environment:
      NVIDIA_DRIVER_CAPABILITIES: compute,utility  # the GPU itself: the reservation below
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1  # or: all
              capabilities: [gpu]
