# tactile-serve on CPU. Build from the repository root:
#   docker build -f docker/Dockerfile -t tactile-serve .
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 \
    TACTILE_STORE=/store \
    OMP_NUM_THREADS=2
RUN apt-get update && apt-get install -y --no-install-recommends libglib2.0-0 && rm -rf /var/lib/apt/lists/*

WORKDIR /app
# CPU-only torch first (from the PyTorch CPU wheel index), so the project's pin does not pull a CUDA build.
RUN pip install --no-cache-dir torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu
COPY pyproject.toml README.md ./
COPY tactile ./tactile
COPY training ./training
COPY model_store ./model_store
COPY service ./service
# The stream route and tactile-rig share the hand framing with the client package (tactile_client.framing).
COPY client ./client
RUN pip install --no-cache-dir .

# The store lives on a volume: published versions and registered sensors survive container restarts.
VOLUME ["/store"]
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s \
  CMD python -c "import urllib.request,sys; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/v2/health/ready').status==200 else 1)"
CMD ["tactile-serve", "--host", "0.0.0.0", "--port", "8000"]
