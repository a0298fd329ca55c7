# syntax=docker/dockerfile:1
#
# One image for every Python service of the PCADS stack (vehicle-sim, operator-sim,
# mitm-proxy, detector) and the `tod` CLI; docker-compose.yml picks the service
# with `command:`. Build context: the repository root
#   docker build -f deploy/Dockerfile -t pcads-stack:0.1.0 .
# Third-party versions come from requirements/constraints.txt, the same pins as
# the development venv, so the container runs the code the tests ran.
FROM python:3.11-slim-bookworm

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_ROOT_USER_ACTION=ignore

WORKDIR /src

# Sources of the installable parts only (see Dockerfile.dockerignore for what
# never enters the build context: venvs, git, caches, tests).
COPY requirements/constraints.txt requirements/constraints.txt
COPY proto proto
COPY libs libs
COPY services services
COPY cli cli

# Non-editable installs into the image's site-packages; the local parts resolve
# each other (tod-proto, tod-common, ...) from the paths on this command line.
RUN python -m pip install -c requirements/constraints.txt \
        ./proto \
        ./libs/tod-common \
        ./services/vehicle-sim \
        ./services/operator-sim \
        ./services/mitm-proxy \
        ./services/detector \
        ./cli \
    && python -m pip check

# The detector's per-sample core and the messages' authentication compiled with mypyc (tod_common.native: the
# same arithmetic, less CPU per message) in the installed packages; the compiler and mypy leave in the same layer.
RUN apt-get update \
    && apt-get install -y --no-install-recommends gcc libc6-dev \
    && python -m pip install -c requirements/constraints.txt mypy setuptools \
    && python -m tod_common.native_build build tod_common tod_detector \
    && python -m pip uninstall -y mypy \
    && apt-get purge -y --auto-remove gcc libc6-dev \
    && rm -rf /var/lib/apt/lists/* \
    && TOD_NATIVE=1 python -c "import tod_common.secoc, tod_detector.core"

# Unprivileged runtime user; /data holds the detector's SQLite file (a named
# volume in compose is initialised from this directory, ownership included).
RUN groupadd --system --gid 10001 tod \
    && useradd --system --uid 10001 --gid tod --home-dir /home/tod --create-home --shell /usr/sbin/nologin tod \
    && mkdir -p /data \
    && chown tod:tod /data

USER tod
WORKDIR /home/tod

# Ports the services use in compose (documentation only): detector REST/metrics,
# mitm-proxy REST/metrics, vehicle-sim and operator-sim /metrics.
EXPOSE 8080 8082 9101 9102

CMD ["tod", "--help"]
