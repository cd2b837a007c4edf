# GPU variant: CUDA torch in the image and every GPU of the host offered to the Ray workers
# (needs the NVIDIA Container Toolkit). Trials ask for GPUs with `resources: {gpu: 0.5}` in the
# spec; the trial's device (`device: auto`) then picks CUDA.
#   docker compose -f docker-compose.yml -f docker-compose.gpu.yml up -d --build
services:
  mlflow:
    build:
      context: .
      args:
        TORCH_INDEX: https://download.pytorch.org/whl/cu128
  ray-head:
    build:
      context: .
      args:
        TORCH_INDEX: https://download.pytorch.org/whl/cu128
  ray-worker:
    build:
      context: .
      args:
        TORCH_INDEX: https://download.pytorch.org/whl/cu128
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: all
              capabilities: [gpu]
