# syntax=docker/dockerfile:1
# The mp-rbfn server: `mp-rbfn serve` (REST :8000, gRPC :50051) with the `serve` extra only (onnxruntime,
# FastAPI, gRPC: no torch, no casadi) and the repository's default model. Build from the repository root:
#
#   docker build -f docker/server.Dockerfile -t mp-rbfn-server .
#   docker run --rm -p 127.0.0.1:8000:8000 -p 127.0.0.1:50051:50051 mp-rbfn-server   # flags may follow: --threads 2
#   docker run --rm -p 127.0.0.1:8000:8000 -p 127.0.0.1:50051:50051 -v "$PWD/models:/srv/models:ro" mp-rbfn-server
#   docker run --rm -p 8000:8000 -p 50051:50051 -e MPRBFN_AUTH_TOKEN=... mp-rbfn-server     # all interfaces: a token
#
# Every `mp-rbfn serve` flag is also an environment variable MPRBFN_<FLAG> (mp_rbfn/service/settings.py).

# ---- builder: a virtual environment with the serve dependencies and the project's wheel ----
FROM python:3.11-slim-bookworm AS builder

ENV PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
# pip >= 25.3 for --build-constraint: the wheel's isolated build gets constraints.txt's grpcio-tools.
RUN pip install --no-cache-dir pip==26.3

WORKDIR /src
# Dependencies first, from pyproject.toml alone: this layer is rebuilt only when it or the pins change.
COPY pyproject.toml constraints.txt ./
COPY docker/requirements.py /tmp/requirements.py
RUN python /tmp/requirements.py serve > /tmp/requirements.txt \
    && pip install --no-cache-dir -c constraints.txt -r /tmp/requirements.txt

# The project: setup.py's build_py generates mp_rbfn/service/grpc_gen from protos/ (grpcio-tools, a build requirement)
# and puts the generated modules into the wheel; its dependencies are installed above, hence --no-deps.
COPY setup.py README.md ./
COPY protos/ protos/
COPY mp_rbfn/ mp_rbfn/
RUN pip wheel --no-cache-dir --no-deps --build-constraint constraints.txt --wheel-dir /tmp/wheels . \
    && pip install --no-cache-dir --no-deps /tmp/wheels/mp_rbfn-*.whl \
    && python -I -c "import mp_rbfn.service.grpc_gen.mprbfn.v1.motion_primitives_pb2_grpc, mp_rbfn.service.server" \
    && python -I -c "import importlib.util as u, sys; bad = [m for m in ('torch', 'casadi') if u.find_spec(m)]; sys.exit(f'the server image must not have {bad}' if bad else None)" \
    && mp-rbfn serve --help > /dev/null

# ---- runtime: the virtual environment, the default model, a non-root user ----
FROM python:3.11-slim-bookworm AS runtime

LABEL org.opencontainers.image.title="mp-rbfn-server" \
      org.opencontainers.image.description="Learned vehicle motion primitives (MP-RBFN) over REST and gRPC"

# uid/gid 10001, the same in the trainer image: it publishes into the same models volume.
RUN groupadd --system --gid 10001 mprbfn \
    && useradd --system --no-log-init --uid 10001 --gid 10001 --create-home --home-dir /home/mprbfn \
       --shell /usr/sbin/nologin mprbfn \
    && install -d -o 10001 -g 10001 /srv/models

COPY --from=builder /opt/venv /opt/venv
# The default model. An empty named volume mounted here is initialised from this content (and ownership)
# the first time; a bind mount hides it.
COPY --chown=10001:10001 models/ /srv/models/

# The server binds loopback by default; in a container it must listen on the container's interfaces (what
# reaches them is the publisher's choice: docker run -p 127.0.0.1:8000:8000, compose's ports).
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    MPRBFN_MODELS_DIR=/srv/models \
    MPRBFN_HOST=0.0.0.0
VOLUME ["/srv/models"]
WORKDIR /home/mprbfn
USER 10001:10001

EXPOSE 8000 50051
# Ready = a model is loaded and the server is not draining. No curl in the slim image, and the check must follow
# the server's settings (the environment and the flags given to `docker run`): its port, https with --tls-cert
# (verified against that certificate), health open with a token. mp_rbfn/service/healthcheck.py.
HEALTHCHECK --interval=15s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-m", "mp_rbfn.service.healthcheck"]
# The server stops accepting on SIGTERM, lets in-flight requests finish (MPRBFN_SHUTDOWN_GRACE_S, 30 s) and
# exits 0; give it longer than that before SIGKILL (docker stop -t 40, compose stop_grace_period).
STOPSIGNAL SIGTERM
ENTRYPOINT ["mp-rbfn", "serve"]
