# tactile-serve on a Ray cluster of two containers sharing the store volume (docs/scale-out.md):
#   export RAY_AUTH_TOKEN=$(python -c "import secrets; print(secrets.token_hex(32))") TACTILE_API_KEY=secret
#   docker compose -f docker/compose.ray.yaml up --build
# The head runs Ray's GCS, Serve's controller and a proxy on :8000, and deploys docker/ray-serve.yaml; the worker
# joins it and runs its own proxy (also :8000 inside its container) and replicas. More workers:
#   docker compose -f docker/compose.ray.yaml up --scale ray-worker=3
x-tactile: &tactile
  build:
    context: ..
    # The service image with the ray extra (docker/Dockerfile without it is the single-process image).
    dockerfile_inline: |
      FROM python:3.11-slim
      ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 TACTILE_STORE=/store
      RUN apt-get update && apt-get install -y --no-install-recommends libglib2.0-0 procps && rm -rf /var/lib/apt/lists/*
      WORKDIR /app
      RUN pip install --no-cache-dir torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu
      COPY pyproject.toml README.md ./
      COPY tactile ./tactile
      COPY training ./training
      COPY model_store ./model_store
      COPY service ./service
      COPY client ./client
      COPY docker/ray-serve.yaml ./docker/ray-serve.yaml
      RUN pip install --no-cache-dir ".[ray]"
  image: tactile-serve-ray
  environment:
    TACTILE_STORE: /store
    TACTILE_API_KEY: ${TACTILE_API_KEY:-}
    # Ray's token authentication: every node of the cluster needs the same token.
    RAY_AUTH_MODE: token
    RAY_AUTH_TOKEN: ${RAY_AUTH_TOKEN:?set RAY_AUTH_TOKEN (the same token for every node)}
    # Each node's proxy closes a stream whose replica died with 1012 (service.ray_serve.ReplicaLossMiddleware).
    RAY_SERVE_HTTP_PROXY_CALLBACK_IMPORT_PATH: service.ray_serve:proxy_middlewares
    # Ray starts workers (replicas, proxies) at niceness 15; replicas serve streams: run them at normal priority.
    RAY_worker_niceness: "0"
  volumes:
    # One store for every replica on every node: hot reload, sensor registration and calibration results reach
    # them all through it (a named volume here; NFS or another shared filesystem across machines).
    - tactile-store:/store
  shm_size: 2gb # Ray's object store lives in /dev/shm
services:
  ray-head:
    <<: *tactile
    ports:
      - "8000:8000" # Serve's proxy on the head (the worker's proxy: publish its port, or a load balancer)
      - "8265:8265" # Ray's dashboard (serve deploy talks to it)
    command: >
      sh -c "ray start --head --port=6379 --dashboard-host=0.0.0.0 --disable-usage-stats &&
             serve deploy docker/ray-serve.yaml &&
             exec sleep infinity"
    healthcheck:
      # Through this node's proxy: at least one replica is ready.
      test: ["CMD", "python", "-c", "import urllib.request,sys; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/v2/health/ready').status==200 else 1)"]
      interval: 10s
      timeout: 3s
      start_period: 120s
    restart: unless-stopped
  ray-worker:
    <<: *tactile
    command: ray start --address=ray-head:6379 --disable-usage-stats --block
    depends_on:
      - ray-head
    restart: unless-stopped
volumes:
  tactile-store:
