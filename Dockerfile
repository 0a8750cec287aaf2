# syntax=docker/dockerfile:1
# mine-motion-prediction serving image: python -m service (FastAPI + onnxruntime on CPU) with the default
# model and the sample maps baked in. No torch, no onnx, no compilers, no pip in the final stage.
#
#   docker build -t mine-motion-prediction .
#   docker run --rm -p 8000:8000 mine-motion-prediction                         # the demo site
#   docker run --rm -p 8000:8000 -v /srv/mine/maps:/app/maps:ro mine-motion-prediction   # a mine's own maps
#   docker stop --time 30 CONTAINER                                              # graceful: drain, finish, exit 0
#
# Settings are MMP_* environment variables (docs/api.md, "Settings"), e.g. -e MMP_ORT_INTRA_OP_THREADS=2.
# BASE must provide python3 (3.11+) with the venv module: the public python:3.11-slim, or a local Debian
# bookworm image with python3 + python3-venv (bench/container_test.sh builds one with debootstrap).
# MODEL is the model file baked in as /app/models/default.onnx. deploy/docker/wheels/ may hold a
# wheelhouse for offline builds (see its README).
ARG BASE=python:3.11-slim

# ---------------------------------------------------------------- build: a venv with the pinned serving install
FROM ${BASE} AS build
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1 PYTHONDONTWRITEBYTECODE=1
COPY deploy/docker/requirements.txt /build/requirements.txt
COPY deploy/docker/wheels/ /build/wheels/
SHELL ["/bin/sh", "-eu", "-c"]
# --no-compile: the final stage compiles only the modules the service imports (saves ~15 MB).
# Dropped: pip/setuptools, test suites, type stubs, onnxruntime's offline tooling (transformers,
# quantization, tools: never imported when serving).
RUN python3 -m venv /opt/venv \
 && if ls /build/wheels/*.whl >/dev/null 2>&1; then export PIP_NO_INDEX=1 PIP_FIND_LINKS=/build/wheels; fi \
 && /opt/venv/bin/pip install --no-compile --no-deps --only-binary=:all: -r /build/requirements.txt \
 && /opt/venv/bin/pip check \
 && /opt/venv/bin/pip uninstall -y -q pip setuptools \
 && SP=$(/opt/venv/bin/python -c "import sysconfig; print(sysconfig.get_paths()['purelib'])") \
 && rm -rf "$SP/onnxruntime/transformers" "$SP/onnxruntime/quantization" "$SP/onnxruntime/tools" \
 && find "$SP" -depth \( -type d \( -name tests -o -name __pycache__ \) -exec rm -rf {} + \) -o \( -name '*.pyi' -delete \) \
 && chmod -R a+rX,go-w /opt/venv

# ---------------------------------------------------------------- the service
FROM ${BASE} AS service
ARG MODEL=models/default.onnx
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    MMP_HOST=0.0.0.0 \
    MMP_PORT=8000 \
    MMP_MODEL_PATH=/app/models/default.onnx \
    MMP_MAPS_DIR=/app/maps \
    MMP_ORT_INTRA_OP_THREADS=1 \
    MMP_PREPARE_THREADS=2 \
    MMP_DRAIN_DELAY_S=2 \
    MMP_GRACEFUL_TIMEOUT_S=20 \
    MMP_MAX_HEADER_BYTES=16384 \
    MMP_HEADER_TIMEOUT_S=10 \
    MMP_BODY_TIMEOUT_S=20 \
    MMP_MAX_CONNECTIONS=512 \
    MMP_MAX_INFLIGHT_BODY_BYTES=67108864
SHELL ["/bin/sh", "-eu", "-c"]
RUN (getent group 10001 >/dev/null || groupadd --system --gid 10001 mmp) \
 && (getent passwd 10001 >/dev/null || useradd --system --uid 10001 --gid 10001 --no-create-home --home-dir /app --shell /usr/sbin/nologin mmp)
COPY --from=build /opt/venv /opt/venv
WORKDIR /app
COPY service/ /app/service/
COPY deploy/docker/healthcheck.py /app/healthcheck.py
COPY maps/ /app/maps/
# Import what serving imports once, writing bytecode for exactly those modules (the root filesystem
# may be read-only at run time), and fail the build if the serving install is incomplete.
RUN find /app/service -name '__pycache__' -prune -exec rm -rf {} + \
 && PYTHONDONTWRITEBYTECODE='' python3 -c "import service.__main__, service.api, service.predictor, service.render, uvicorn.lifespan.on, uvicorn.protocols.http.h11_impl, uvicorn.loops.asyncio" \
 && chmod -R a+rX,go-w /app
COPY ${MODEL} /app/models/default.onnx
USER 10001:10001
EXPOSE 8000
STOPSIGNAL SIGTERM
# Ready = model loaded, warmed up, not draining. start-period covers the model load and warm-up.
HEALTHCHECK --interval=10s --timeout=3s --start-period=30s --retries=3 CMD ["python3", "/app/healthcheck.py"]
# SIGHUP (reload the maps) is ignored from the first instant: the shell's trap is inherited through exec until
# service/__main__.py installs its own handler; python3 then runs as PID 1 and receives SIGTERM itself.
CMD ["/bin/sh", "-c", "trap '' HUP; exec python3 -m service"]
