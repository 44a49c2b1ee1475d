# bonedrill: the app (HTTP API, browser page, live websocket) and its 3D viewer.
# Build from the repository root:  docker build -f docker/Dockerfile -t bonedrill .
# See docker/README.md for running it (and docker/compose.yml).

# Python 3.11 in both stages: the version CI runs and constraints.txt was frozen with
# (pyproject.toml accepts 3.11-3.13).

# --- builder: the package and its dependencies in a virtual environment ---------------------
FROM python:3.11-slim AS builder

# PIP_CONSTRAINT: the same versions as scripts/setup.sh installs (constraints.txt)
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_CONSTRAINT=/src/constraints.txt \
    PYTHONDONTWRITEBYTECODE=1

RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH

WORKDIR /src
# Dependencies first (cached while only the code changes), then the code.
COPY pyproject.toml README.md constraints.txt ./
COPY services ./services
COPY app ./app
# The bridges (ROS bags, OpenIGTLink, Net F/T) and PostgreSQL's driver are included.
# The local project is installed; its dependencies' versions are those of constraints.txt.
# hadolint ignore=DL3013
RUN pip install ".[bridges,postgres]"

# The app serves the browser page from <site-packages>/frontend (next to the app package).
COPY . /tmp/context
RUN site="$(python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')" \
    && if [ -d /tmp/context/frontend ]; then cp -r /tmp/context/frontend "$site/frontend"; fi \
    && rm -rf /tmp/context

# --- runtime: the virtual environment on a slim base, as a non-root user ---------------------
FROM python:3.11-slim AS runtime

# open3d's library links libusb-1.0 (and libudev, X11, GL/EGL, loaded at import even headless).
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends \
        libusb-1.0-0 libudev1 libidn2-0 libx11-6 libgl1 libegl1 \
    && rm -rf /var/lib/apt/lists/*

RUN groupadd --system --gid 10001 bonedrill \
    && useradd --system --uid 10001 --gid bonedrill --create-home --home-dir /home/bonedrill bonedrill \
    && mkdir -p /data \
    && chown bonedrill:bonedrill /data

COPY --from=builder /opt/venv /opt/venv

ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    MPLCONFIGDIR=/tmp/matplotlib \
    NUMBA_CACHE_DIR=/tmp/numba \
    BONEDRILL_DATA_DIR=/data \
    BONEDRILL_VISER_PORT=8080

VOLUME ["/data"]
# numeric, so the platform can tell it is not root (runAsNonRoot)
USER 10001:10001
WORKDIR /home/bonedrill

# 8000: HTTP API, browser page, websockets and the 3D viewer (/viewer/, behind the token; viser
# itself listens on the container's loopback, port 8080, and is not published).
EXPOSE 8000

HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/api/health', timeout=4)"]

CMD ["bonedrill", "serve", "--host", "0.0.0.0", "--port", "8000"]
