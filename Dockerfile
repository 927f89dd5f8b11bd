# usfnav: learner, actors and scene generation in one image (deploy/README.md, "Containers, compose and Kubernetes").
#   docker build -t usfnav:0.1.0 .                      # CPU torch (the default target)
#   docker build -t usfnav:0.1.0-cuda --target cuda .   # CUDA torch; run with --gpus all
# The CLI is the entry point: docker run usfnav:0.1.0 learner --help

# bookworm and 3.11: the Debian release and Python that CI tests on
ARG PYTHON_IMAGE=python:3.11-slim-bookworm

FROM ${PYTHON_IMAGE} AS base
# MuJoCo renders the scenes headless through EGL: libegl1 brings Mesa's EGL, libgl1-mesa-dri its software
# rasterizer for hosts without a GPU, libgl1/libgles2 the GL entry points MuJoCo loads
RUN apt-get update \
    && apt-get install -y --no-install-recommends libegl1 libgl1 libgles2 libgl1-mesa-dri \
    && rm -rf /var/lib/apt/lists/*
# a fixed uid, so that Kubernetes' runAsUser/fsGroup and compose's user: can name it; HOME is writable by any
# uid because compose runs the image as the host user (to read its 0600 keys) and caches land in HOME
RUN useradd --uid 10001 --user-group --home-dir /home/usfnav --create-home --shell /usr/sbin/nologin usfnav \
    && chmod 1777 /home/usfnav
ENV MUJOCO_GL=egl \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /opt/usfnav
# only what the package needs, so that editing docs or tests does not invalidate the install layer;
# deploy/configs stays here too: learner --config /opt/usfnav/deploy/configs/distributed.toml
COPY pyproject.toml README.md ./
COPY .ci/constraints.txt .ci/constraints.txt
COPY common common
COPY actor actor
COPY learner learner
COPY deploy deploy

FROM base AS cuda
# PyPI's torch is the CUDA build (its CUDA libraries come as nvidia-* wheels, so the slim base suffices);
# name another index for another CUDA version, e.g. --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu128
ARG TORCH_INDEX=https://pypi.org/simple
RUN pip install --extra-index-url "${TORCH_INDEX}" -c .ci/constraints.txt . && rm -rf build *.egg-info
# EGL on the GPU needs the driver's graphics libraries from the NVIDIA container toolkit
ENV NVIDIA_DRIVER_CAPABILITIES=compute,utility,graphics
USER 10001:10001
WORKDIR /home/usfnav
EXPOSE 7447
ENTRYPOINT ["usfnav"]

# the last stage is the default target: CPU torch, as in CI
FROM base AS cpu
# .ci/constraints.txt pins torch==2.13.0, which on PyPI alone is the CUDA build (gigabytes of nvidia-* wheels);
# the CPU index offers 2.13.0+cpu, which satisfies the pin and wins as the higher local version
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
RUN pip install --extra-index-url "${TORCH_INDEX}" -c .ci/constraints.txt . && rm -rf build *.egg-info
USER 10001:10001
WORKDIR /home/usfnav
# the learner's Zenoh port; the dashboard (9876) stays on the pod's loopback in the secure profile
EXPOSE 7447
ENTRYPOINT ["usfnav"]
