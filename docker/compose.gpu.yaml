# GPU override:  docker compose -f docker/compose.yaml -f docker/compose.gpu.yaml up -d
# The image's "gpu" target (onnxruntime-gpu, CUDA 12 + cuDNN 9 wheels); needs the NVIDIA container
# toolkit on the host.  One GPU per replica: replicas x 1 GPU must exist.
services:
  drape:
    build:
      target: gpu
    image: ${DRAPE_IMAGE_GPU:-drape:gpu}
    environment:
      DRAPE_BACKEND: ${DRAPE_BACKEND:-cuda}     # or tensorrt (engines cached under ~/.cache/drape/trt)
      DRAPE_THREADS: "1"                        # the CPU side only normalises and merges
    deploy:
      replicas: ${DRAPE_REPLICAS:-1}
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
