# syntax=docker/dockerfile:1
# The mp-rbfn trainer: `mp-rbfn generate | train | publish | solve` with the `train` extra (casadi, the CPU
# build of torch, dask/distributed, onnx) and, for `mp-rbfn publish`'s ONNX parity check and the CLI's
# settings, the `serve` extra (onnxruntime, pydantic-settings). Also runs `dask scheduler` / `dask worker`.
# Build from the repository root:
#
#   docker build -f docker/trainer.Dockerfile -t mp-rbfn-trainer .
#   docker build -f docker/trainer.Dockerfile --build-arg TORCH_FIND_LINKS=<dir or URL> -t mp-rbfn-trainer .  # see below
#   docker run --rm -v mp-rbfn_data:/work/data mp-rbfn-trainer generate --out /work/data/quick --v0 5 8 --fraction 0.2
#
# Datasets and runs go to /work/data, published models to /srv/models (both volumes).

# ---- builder: a virtual environment with torch (CPU), the dependencies and the project's wheel ----
FROM python:3.11-slim-bookworm AS builder

ENV PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
# pip >= 25.3 for --build-constraint: the wheel's isolated build gets constraints.txt's grpcio-tools.
RUN pip install --no-cache-dir pip==26.3

WORKDIR /src
COPY constraints.txt ./
# torch first, in a layer of its own (the largest; it changes only with the pin): the CPU build. The version is
# constraints.txt's pin; the `torch` of the train extra is then satisfied. Where it comes from is a build arg:
#   TORCH_INDEX_URL   PyTorch's CPU wheel index (the default)
#   TORCH_FIND_LINKS  instead, a directory or URL holding the wheel (pip --find-links, no index: nothing else
#                     can be picked), e.g. with podman a host directory mounted into the build:
#                     podman build -v /opt/wheels:/wheels:ro --build-arg TORCH_FIND_LINKS=/wheels ...
#                     torch's own dependencies then come from PyPI in the next layer.
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ARG TORCH_FIND_LINKS=""
RUN if [ -n "$TORCH_FIND_LINKS" ]; then \
        pip install --no-cache-dir -c constraints.txt --no-index --find-links "$TORCH_FIND_LINKS" --no-deps torch==2.13.0; \
    else \
        pip install --no-cache-dir -c constraints.txt --index-url "$TORCH_INDEX_URL" torch==2.13.0; \
    fi

# The other dependencies, from pyproject.toml alone: rebuilt only when it or the pins change.
COPY pyproject.toml ./
COPY docker/requirements.py /tmp/requirements.py
RUN python /tmp/requirements.py serve train > /tmp/requirements.txt \
    && pip install --no-cache-dir -c constraints.txt -r /tmp/requirements.txt

# The project (setup.py generates mp_rbfn/service/grpc_gen from protos/ into the wheel); dependencies are above.
COPY setup.py README.md ./
COPY protos/ protos/
COPY mp_rbfn/ mp_rbfn/
RUN pip wheel --no-cache-dir --no-deps --build-constraint constraints.txt --wheel-dir /tmp/wheels . \
    && pip install --no-cache-dir --no-deps /tmp/wheels/mp_rbfn-*.whl \
    && python -I -c "import casadi, distributed, onnx, onnxruntime, torch, mp_rbfn.training.dataset.generate, mp_rbfn.training.learning.publish" \
    && python -I -c "import torch, sys; sys.exit(None if torch.version.cuda is None else 'not the CPU build')" \
    && mp-rbfn train --help > /dev/null

# ---- runtime: the virtual environment, a non-root user, the data and models volumes ----
FROM python:3.11-slim-bookworm AS runtime

LABEL org.opencontainers.image.title="mp-rbfn-trainer" \
      org.opencontainers.image.description="MP-RBFN dataset generation (CasADi, Dask), training (PyTorch, CPU), publishing"

# uid/gid 10001, the same as the server image's: both write or read the same models volume.
RUN groupadd --system --gid 10001 mprbfn \
    && useradd --system --no-log-init --uid 10001 --gid 10001 --create-home --home-dir /home/mprbfn \
       --shell /usr/sbin/nologin mprbfn \
    && install -d -o 10001 -g 10001 /work /work/data /srv/models

COPY --from=builder /opt/venv /opt/venv
# The default model too, so the models volume starts with it whichever image first mounts it empty.
COPY --chown=10001:10001 models/ /srv/models/

ENV PATH=/opt/venv/bin:$PATH \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    MPLBACKEND=Agg \
    MPRBFN_MODELS_DIR=/srv/models
WORKDIR /work
VOLUME ["/work/data", "/srv/models"]
USER 10001:10001

# `mp-rbfn publish` defaults to the source tree's models/; in this image always pass --models-dir /srv/models.
ENTRYPOINT ["mp-rbfn"]
CMD ["--help"]
