# mp-rbfn on Docker Compose (the compose specification; no `version:` key). From the repository root:
#
#   docker compose -f docker/docker-compose.yml up -d server                             # REST :8000, gRPC :50051
#   docker compose -f docker/docker-compose.yml --profile train run --rm trainer         # generate, train, publish
#   docker compose -f docker/docker-compose.yml --profile distributed up -d --scale dask-worker=4 dask-worker
#   docker compose -f docker/docker-compose.yml --profile distributed run --rm trainer-distributed
#   docker compose -f docker/docker-compose.yml --profile scale up -d nginx              # 2 replicas behind nginx
#
# Volumes (named, so they outlive the containers):
#   models  the model registry (<name>/<version>/{model.onnx, manifest.json}) at /srv/models: read-only in the
#           servers, read-write in the trainers. A version a trainer publishes is picked up by the running
#           servers (they rescan every MPRBFN_POLL_INTERVAL_S, 2 s) and switched to without a restart.
#           Seeding: Docker initialises an EMPTY named volume from the image's content at the mount point (files
#           and ownership) the first time a container mounts it. Both images hold the default model at
#           /srv/models, owned by uid 10001 (the user of both), so the volume starts with models/mp-rbfn/1 and
#           is writable by the trainer, whichever service creates it. This happens once: a rebuilt image's
#           default model does not replace what the volume holds (`docker volume rm mp-rbfn_models` starts over).
#   data    datasets and training runs at /work/data; `mp-rbfn generate` and `mp-rbfn train` resume from it.

name: mp-rbfn

x-server: &server
  image: mp-rbfn-server:latest
  build:
    context: ..
    dockerfile: docker/server.Dockerfile
  environment:
    MPRBFN_MODELS_DIR: /srv/models
    # All of the container's interfaces (the server's own default is loopback); the ports below publish on the
    # host's loopback only. To publish wider, set a bearer token (MPRBFN_AUTH_TOKEN) and, ideally, TLS.
    MPRBFN_HOST: 0.0.0.0
    # threads a large batch is split across: the CPU limit below (the default, os.cpu_count(), sees the host's cores).
    MPRBFN_THREADS: "2"
  volumes:
    - models:/srv/models:ro
  healthcheck:  # the image's HEALTHCHECK, restated (it follows the server's port, TLS and token settings)
    test: ["CMD", "python", "-m", "mp_rbfn.service.healthcheck"]
    interval: 15s
    timeout: 5s
    retries: 3
    start_period: 30s
  # The server drains on SIGTERM for MPRBFN_SHUTDOWN_GRACE_S (30 s) and exits 0: allow longer before SIGKILL.
  stop_signal: SIGTERM
  stop_grace_period: 40s
  restart: unless-stopped

x-server-limits: &server-limits
  cpus: "2"
  memory: 2G

x-trainer-image: &trainer-image
  image: mp-rbfn-trainer:latest
  build:
    context: ..
    dockerfile: docker/trainer.Dockerfile
  init: true  # reaps the solver worker processes and forwards signals

services:
  server:
    <<: *server
    ports:
      - "127.0.0.1:8000:8000"    # REST, /docs, /metrics, /v2
      - "127.0.0.1:50051:50051"  # gRPC
    deploy:
      resources:
        limits: *server-limits

  # Generate the paper's grid, train the default MP-RBFN and publish it as the next version into the models
  # volume. Every step resumes: run it again after an interruption. (Running it again after it finished
  # publishes the same run once more, as a new version.)
  trainer:
    <<: *trainer-image
    profiles: [train]
    volumes:
      - data:/work/data
      - models:/srv/models
    entrypoint:
      - sh
      - -c
      - >-
        mp-rbfn generate --out /work/data/ds
        && mp-rbfn train --data /work/data/ds --out /work/data/run --epochs 60 --batch-size 256
        && mp-rbfn publish /work/data/run --models-dir /srv/models

  # A Dask cluster from the trainer image (the workers import mp_rbfn.training.dataset.generate and casadi):
  #   docker compose -f docker/docker-compose.yml --profile distributed up -d --scale dask-worker=4 dask-worker
  dask-scheduler:
    <<: *trainer-image
    profiles: [distributed]
    entrypoint: ["dask"]
    command: ["scheduler", "--port", "8786", "--no-dashboard"]
    healthcheck:
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 8786), timeout=3).close()"]
      interval: 10s
      timeout: 5s
      retries: 5
      start_period: 10s
    restart: unless-stopped

  dask-worker:
    <<: *trainer-image
    profiles: [distributed]
    # One single-threaded worker process per core available to the container (nworkers -1 = CPU_COUNT;
    # `--nworkers auto` would pick its own thread count and ignore --nthreads).
    entrypoint: ["dask"]
    command: ["worker", "tcp://dask-scheduler:8786", "--nworkers", "-1", "--nthreads", "1"]
    depends_on:
      dask-scheduler:
        condition: service_healthy
    restart: unless-stopped

  # The trainer's pipeline with generation on the Dask cluster (same dataset as the local run: the same
  # directory, so either one resumes the other; the coordinator here writes the shards, the workers need no volume).
  trainer-distributed:
    <<: *trainer-image
    profiles: [distributed]
    volumes:
      - data:/work/data
      - models:/srv/models
    depends_on:
      dask-scheduler:
        condition: service_healthy
      dask-worker:
        condition: service_started
    entrypoint:
      - sh
      - -c
      - >-
        mp-rbfn generate --out /work/data/ds --scheduler tcp://dask-scheduler:8786
        && mp-rbfn train --data /work/data/ds --out /work/data/run --epochs 60 --batch-size 256
        && mp-rbfn publish /work/data/run --models-dir /srv/models

  # Profile `scale`: server replicas (no published ports) behind nginx, which round-robins REST on
  # host port 8080 and gRPC on host port 50052 (not 8000/50051, so `server` may run beside it).
  #   docker compose -f docker/docker-compose.yml --profile scale up -d --scale server-replica=3 nginx
  server-replica:
    <<: *server
    profiles: [scale]
    deploy:
      replicas: 2
      resources:
        limits: *server-limits

  nginx:
    image: nginx:1.28-alpine
    profiles: [scale]
    ports:
      - "127.0.0.1:8080:8000"    # REST, round-robin over the replicas
      - "127.0.0.1:50052:50051"  # gRPC (HTTP/2, grpc_pass)
    volumes:
      - ./nginx.conf:/etc/nginx/nginx.conf:ro
    depends_on:
      server-replica:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8000/v2/health/ready"]
      interval: 15s
      timeout: 5s
      retries: 3
    restart: unless-stopped

volumes:
  models:
  data:
