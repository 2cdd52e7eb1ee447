# syntax=docker/dockerfile:1
# CPU image for both processes: the API (default command) and the RQ worker (`python -m worker`).
# Build from the repository root: docker build -f docker/Dockerfile -t deepcollide:cpu .
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /app

# torch first, on a layer of its own: it is the largest and changes least. The CPU index has the
# CPU build; PyPI's Linux wheel is a multi-GB CUDA build this image has no use for.
RUN pip install --index-url https://download.pytorch.org/whl/cpu torch==2.13.0

# Unprivileged user; the registry directory exists and is theirs, so a fresh named volume
# mounted there inherits that ownership.
RUN useradd --create-home --uid 10001 deepcollide \
    && mkdir -p /data/registry \
    && chown deepcollide /data/registry

# The rest of the dependencies at the versions CI tests (requirements/ci.txt as constraints).
COPY requirements/ci.txt requirements/ci.txt
COPY pyproject.toml README.md ./
COPY deepcollide_core deepcollide_core
COPY service service
COPY worker worker
RUN pip install -c requirements/ci.txt .

USER deepcollide
ENV DEEPCOLLIDE_HOST=0.0.0.0 \
    DEEPCOLLIDE_PORT=8000 \
    DEEPCOLLIDE_REGISTRY=/data/registry
EXPOSE 8000

# Liveness of the API; slim has no curl, so Python asks. (The worker overrides this in compose.)
HEALTHCHECK --interval=15s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:' + os.environ.get('DEEPCOLLIDE_PORT', '8000') + '/healthz', timeout=3)"]

CMD ["python", "-m", "service"]
