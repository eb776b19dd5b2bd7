# SurfR service image: the torch-free runtime (onnxruntime on CPU) with the model baked in.
#   docker build -t surfr .
#   docker run -p 8000:8000 -e SURFR_THREADS=2 surfr
FROM python:3.11-slim-bookworm

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# Runtime dependencies only: `pip install .` without extras (no torch, no training packages).
# The ONNX graphs and model.json are package data of surfr.model_artifacts, so the installed package
# carries the model; the build folder is removed afterwards.
COPY pyproject.toml README.md /tmp/build/
COPY service /tmp/build/service
COPY model_artifacts /tmp/build/model_artifacts
RUN pip install /tmp/build && rm -rf /tmp/build

RUN useradd --system --uid 10001 --home-dir /srv/surfr --create-home surfr
USER surfr
WORKDIR /srv/surfr
# The job spool (SURFR_SPOOL_DIR in docker-compose.yml): a volume mounted here keeps this owner.
RUN mkdir -p /srv/surfr/spool

EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"]

# One uvicorn worker per container: scale out with replicas (docker-compose.yml), and set
# SURFR_THREADS to the cores each replica may use. `surfr serve` runs uvicorn with forwarded
# headers trusted only from SURFR_TRUSTED_PROXIES, a request-head deadline and bounded
# connections (docs/operations.md).
# `surfr worker` (the same image) runs the jobs of POST /v1/jobs against SURFR_REDIS_URL.
CMD ["surfr", "serve", "--host", "0.0.0.0", "--port", "8000"]
