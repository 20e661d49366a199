# drivecast in a container: the `etl` service of docker-compose.yml, and the Python SDK worker
# pool that Flink's task managers hand Beam's Python stages to (service `beam-worker`).
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# An extra package index for pip, e.g. https://download.pytorch.org/whl/cpu for a CPU-only
# PyTorch (a much smaller image); empty means PyPI alone.
ARG PIP_EXTRA_INDEX_URL=""
ENV PIP_EXTRA_INDEX_URL=${PIP_EXTRA_INDEX_URL}

WORKDIR /opt/drivecast
COPY pyproject.toml README.md ./
COPY drivecast ./drivecast
COPY pipelines ./pipelines
COPY feature_store ./feature_store
COPY training ./training
COPY serving ./serving
RUN pip install . && useradd --create-home --uid 1000 drivecast && mkdir -p /data \
    && chown drivecast /data

USER drivecast
WORKDIR /data
CMD ["drivecast", "--help"]
