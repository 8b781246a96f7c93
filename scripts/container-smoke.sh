#!/usr/bin/env bash
# Container smoke test: build the images for real and run them (CI runs it from .ci/run). No Docker engine
# and no image registry is needed: podman + runc from Debian's packages, as root, host networking (all traffic
# on 127.0.0.1), and local stand-ins for the base images built from Debian's packages with mmdebstrap, under
# the names the Dockerfiles use, so the Dockerfiles stay as they are.
#
#   scripts/container-smoke.sh                          # server image + compose `server` and `scale` profiles
#   MPRBFN_SMOKE_TRAINER=1 scripts/container-smoke.sh   # + the trainer image: generate -> train -> publish
#
# Checks, each printed as `ok:` or `FAIL:` (any failure exits non-zero):
#   .dockerignore ships only the allow-listed model versions; the server image builds, holds exactly those
#   versions, runs as uid 10001, has the HEALTHCHECK; run with a named registry volume (seeded from the image):
#   ready, the README's curl, REST (JSON, binary) and gRPC (unary, stream) equal the bare ONNX model, the
#   HEALTHCHECK command passes, a version published into the volume is picked up without a restart, SIGTERM
#   during a request lets it finish and exits 0 within the grace period; docker/docker-compose.yml (adapted to
#   host networking by scripts/container_smoke.py): `server`, then `scale` (nginx, two replicas) with REST and
#   gRPC through nginx reaching both replicas; with MPRBFN_SMOKE_TRAINER=1 the trainer image on a tiny slice.
#
# It prints `SKIP:` and exits 0 only where no container can run at all (no root to install podman, podman
# cannot start, or a trivial container fails to run); MPRBFN_SMOKE_REQUIRE=1 makes that a failure.
# Everything it creates (containers, volumes, images, compose projects) is removed on exit; the base-image
# tarballs and the podman-compose venv are kept in MPRBFN_SMOKE_CACHE (default /var/cache/mp-rbfn-smoke).
#
# Settings (environment): MPRBFN_SMOKE_TRAINER (0), MPRBFN_SMOKE_REQUIRE (0), MPRBFN_SMOKE_CACHE,
#   MPRBFN_SMOKE_PORT_BASE (18000: ports BASE..BASE+200 on 127.0.0.1 must be free),
#   MPRBFN_TORCH_FIND_LINKS: a directory holding the torch wheel for the trainer build (default: /opt/wheels
#   when it has torch 2.13.0, else PyTorch's CPU index, the Dockerfile's default).
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD

TRAINER=${MPRBFN_SMOKE_TRAINER:-0}
REQUIRE=${MPRBFN_SMOKE_REQUIRE:-0}
CACHE=${MPRBFN_SMOKE_CACHE:-/var/cache/mp-rbfn-smoke}
BASE=${MPRBFN_SMOKE_PORT_BASE:-18000}
RUN_ID="smoke$$"
PREFIX="mp-rbfn-$RUN_ID"
SERVER_IMAGE="localhost/mp-rbfn-server:$RUN_ID"
TRAINER_IMAGE="localhost/mp-rbfn-trainer:$RUN_ID"
PY_BASE="python:3.11-slim-bookworm"                  # the Dockerfiles' FROM
NGINX_IMAGE="localhost/mp-rbfn-smoke/nginx:trixie"   # stand-in for nginx:1.28-alpine (nginx >= 1.25: `http2 on`)
PODMAN_COMPOSE_VERSION=1.6.0
HTTP=$BASE GRPC=$((BASE + 51))                                     # the server container, then compose `server`
R1_HTTP=$((BASE + 101)) R1_GRPC=$((BASE + 151)) R2_HTTP=$((BASE + 102)) R2_GRPC=$((BASE + 152))  # replicas
NGINX_HTTP=$((BASE + 80)) NGINX_GRPC=$((BASE + 52))
GRACE=30   # MPRBFN_SHUTDOWN_GRACE_S's default, the image's
PASSED=0
STARTED=$SECONDS
WORK=$(mktemp -d /tmp/mp-rbfn-smoke.XXXXXX)
declare -a CREATED_IMAGES=() COMPOSE_PROJECTS=()
PY=$ROOT/.venv/bin/python

say() { printf '[smoke %4ds] %s\n' $((SECONDS - STARTED)) "$*"; }
ok() { PASSED=$((PASSED + 1)); say "ok: $*"; }
fail() {
    say "FAIL: $*" >&2
    echo "smoke: $PASSED passed, 1 failed"
    exit 1
}
skip() {
    if [ "$REQUIRE" = 1 ]; then fail "no container runtime (MPRBFN_SMOKE_REQUIRE=1): $*"; fi
    echo "SKIP: container smoke test: no container runtime can run here: $*"
    exit 0
}
# A step with a time limit; its output goes to a log that is shown if it fails.
step() {
    local limit=$1 name=$2
    shift 2
    local log="$WORK/$name.log" t0=$SECONDS
    if ! timeout --kill-after=10 "$limit" "$@" >"$log" 2>&1; then
        tail -n 40 "$log" >&2
        fail "$name (exit status or time limit of $limit s; log above)"
    fi
    say "$name: $((SECONDS - t0)) s"
}
check() { "$PY" "$ROOT/scripts/container_smoke.py" "$@" || fail "container_smoke.py $1"; PASSED=$((PASSED + 1)); }

cleanup() {
    local rc=$?
    set +e
    trap - EXIT INT TERM
    if [ -n "${NGINX_JOB:-}" ]; then kill "$NGINX_JOB" 2>/dev/null; wait "$NGINX_JOB" 2>/dev/null; fi  # timeout passes it on
    rm -f "$CACHE"/*.partial.tar
    for project in "${COMPOSE_PROJECTS[@]}"; do
        timeout 120 "$COMPOSE" -f "$WORK/compose/compose.yml" -p "$project" --profile scale down -v -t 5 >/dev/null 2>&1
    done
    for c in $(podman ps -aq --filter "name=^$PREFIX" 2>/dev/null); do timeout 60 podman rm -f -t 5 "$c" >/dev/null 2>&1; done
    for v in $(podman volume ls -q --filter "name=^$PREFIX" 2>/dev/null); do podman volume rm -f "$v" >/dev/null 2>&1; done
    for image in "${CREATED_IMAGES[@]}"; do podman rmi -f "$image" >/dev/null 2>&1; done
    # the build's intermediate images: the dangling ones that were not there before
    if [ -f "$WORK/dangling.before" ]; then
        for id in $(podman images -q --no-trunc --filter dangling=true 2>/dev/null); do
            grep -qx "$id" "$WORK/dangling.before" || podman rmi -f "$id" >/dev/null 2>&1
        done
    fi
    rm -rf "$WORK"
    exit "$rc"
}
trap cleanup EXIT
trap 'exit 130' INT TERM

# ---- 1. the tools --------------------------------------------------------------------------------------------
if ! command -v podman >/dev/null || ! command -v runc >/dev/null || ! command -v mmdebstrap >/dev/null \
    || ! command -v curl >/dev/null; then
    [ "$(id -u)" = 0 ] || skip "podman, runc or mmdebstrap missing and not root to install them"
    step 600 apt-install sh -c 'apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq podman runc mmdebstrap curl ca-certificates'
fi
[ "$(id -u)" = 0 ] || skip "rootless podman is not what this test sets up (run it as root)"
# podman's configuration for this run only: the machine's hard limits refuse podman's default ulimits, and
# runc works where crun fails on cgroups.
printf '[containers]\ndefault_ulimits = []\n\n[engine]\nruntime = "runc"\n' >"$WORK/containers.conf"
export CONTAINERS_CONF="$WORK/containers.conf"
timeout 60 podman info >"$WORK/podman-info.log" 2>&1 || skip "podman info fails: $(tail -n 3 "$WORK/podman-info.log")"
podman images -q --no-trunc --filter dangling=true >"$WORK/dangling.before"
[ -x "$PY" ] || step 900 setup scripts/setup.sh
mkdir -p "$CACHE"
if [ ! -x "$CACHE/tools/bin/podman-compose" ]; then
    step 300 podman-compose-install sh -c "python3 -m venv '$CACHE/tools' && '$CACHE/tools/bin/pip' install -q podman-compose==$PODMAN_COMPOSE_VERSION"
fi
COMPOSE="$CACHE/tools/bin/podman-compose"
"$PY" - "$BASE" <<'EOF' || fail "ports $BASE..$((BASE + 200)) on 127.0.0.1 must be free (MPRBFN_SMOKE_PORT_BASE)"
import socket, sys
base = int(sys.argv[1])
for offset in (0, 51, 52, 80, 101, 102, 151, 152):
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the servers do: TIME_WAIT is no conflict
        try:
            s.bind(("127.0.0.1", base + offset))
        except OSError as exc:
            sys.exit(f"127.0.0.1:{base + offset}: {exc}")
EOF

# ---- 2. the base images: local stand-ins from Debian's packages (no registry to pull from) -------------------
# mmdebstrap tarballs are cached; the images imported from them are removed on exit. An image of that name that
# is already there (a real pull) is used and left alone.
standin() {  # name, suite, packages, tarball, import options...
    local name=$1 suite=$2 packages=$3 tarball=$CACHE/$4
    shift 4
    if podman image exists "$name"; then say "$name: already there, used as it is"; return; fi
    if [ ! -s "$tarball" ]; then
        # (mmdebstrap picks the output format from the name's extension: the partial file must end in .tar)
        step 600 "mmdebstrap-$suite" nice -n 5 mmdebstrap --variant=minbase --include="$packages" "$suite" "$tarball.partial.tar"
        mv "$tarball.partial.tar" "$tarball"
    fi
    step 120 "import-$suite" podman import "$@" "$tarball" "$name"
    CREATED_IMAGES+=("$name")
}
# The nginx stand-in is built in the background meanwhile (only the `scale` profile needs it).
if ! podman image exists "$NGINX_IMAGE" && [ ! -s "$CACHE/nginx-trixie.tar" ]; then
    timeout 600 nice -n 5 mmdebstrap --variant=minbase --include=nginx,wget trixie "$CACHE/nginx-trixie.tar.partial.tar" \
        >"$WORK/mmdebstrap-nginx.log" 2>&1 &
    NGINX_JOB=$!
fi
standin "$PY_BASE" bookworm ca-certificates,python3,python3-venv,python3-pip,python-is-python3 python-bookworm.tar \
    --change 'ENV LANG=C.UTF-8' --change 'CMD ["python3"]'
timeout 60 podman run --rm --network host "$PY_BASE" python -c 'print("hello")' >"$WORK/probe.log" 2>&1 \
    || skip "a trivial container does not run: $(tail -n 3 "$WORK/probe.log")"
ok "a container runs (podman $(podman version --format '{{.Client.Version}}'), runc, host network)"

# ---- 3. .dockerignore: only the allow-listed model versions go into the build context -------------------------
mapfile -t SHIPPED < <(sed -n 's|^!models/\([^/*]*/[0-9][0-9]*\)/*$|\1|p' .dockerignore | sort -V)
[ "${#SHIPPED[@]}" -ge 1 ] || fail ".dockerignore allow-lists no model version (!models/<name>/<version>)"
for v in "${SHIPPED[@]}"; do
    [ -s "models/$v/model.onnx" ] && [ -s "models/$v/manifest.json" ] || fail ".dockerignore ships models/$v, which is not a model version here"
done
mkdir -p "$WORK/ctx/models/mp-rbfn/99999" "$WORK/ctx/models/mp-rbfn/.staging-7-x" "$WORK/ctx/models/smoke-experiment/1"
cp .dockerignore "$WORK/ctx/"
for v in "${SHIPPED[@]}"; do mkdir -p "$WORK/ctx/models/$v" && touch "$WORK/ctx/models/$v/model.onnx"; done
touch "$WORK/ctx/models/mp-rbfn/99999/model.onnx" "$WORK/ctx/models/mp-rbfn/.staging-7-x/model.onnx" \
    "$WORK/ctx/models/mp-rbfn/.publish.lock" "$WORK/ctx/models/smoke-experiment/1/model.onnx"
printf 'FROM %s\nCOPY models/ /m/\n' "$PY_BASE" >"$WORK/ctx/Dockerfile"
CREATED_IMAGES+=("localhost/$PREFIX-ignore")
step 120 ignore-build podman build --layers=false --network none -t "$PREFIX-ignore" "$WORK/ctx"
got=$(podman run --rm --network none --no-healthcheck --entrypoint sh "$PREFIX-ignore" -c 'cd /m && find . -name model.onnx | sort -V')
want=$(for v in "${SHIPPED[@]}"; do echo "./$v/model.onnx"; done)
[ "$got" = "$want" ] || fail ".dockerignore: a context with local experiments gives the image [$got], expected [$want]"
ok ".dockerignore: of a registry with local experiments only ${SHIPPED[*]} reach the image"

# ---- 4. the server image -------------------------------------------------------------------------------------
# pip in the build trusts the host's CA bundle (mounted, and named in a pip.conf mounted for the build only).
printf '[global]\ncert = /etc/ssl/certs/ca-certificates.crt\n' >"$WORK/pip.conf"
BUILD=(podman build --format docker --network host
    -v /etc/ssl/certs/ca-certificates.crt:/etc/ssl/certs/ca-certificates.crt:ro -v "$WORK/pip.conf:/etc/pip.conf:ro")
CREATED_IMAGES+=("$SERVER_IMAGE")
t0=$SECONDS
step 900 server-build nice -n 5 "${BUILD[@]}" -f docker/server.Dockerfile -t "$SERVER_IMAGE" .
SERVER_BUILD_S=$((SECONDS - t0))
size=$(podman image inspect --format '{{.Size}}' "$SERVER_IMAGE")
base_size=$(podman image inspect --format '{{.Size}}' "$PY_BASE")
ok "server image built in $SERVER_BUILD_S s: $((size / 1000000)) MB ($(((size - base_size) / 1000000)) MB over the $((base_size / 1000000)) MB base)"
[ "$(podman image inspect --format '{{.Config.User}}' "$SERVER_IMAGE")" = "10001:10001" ] || fail "the image's USER is not 10001:10001"
health=$(podman image inspect --format '{{json .Config.Healthcheck}}' "$SERVER_IMAGE")
case $health in *mp_rbfn.service.healthcheck*) ok "image: USER 10001:10001, HEALTHCHECK python -m mp_rbfn.service.healthcheck (/v2/health/ready, TLS-aware)" ;; *) fail "no HEALTHCHECK (python -m mp_rbfn.service.healthcheck) in the image: $health" ;; esac
got=$(podman run --rm --network none --no-healthcheck --entrypoint sh "$SERVER_IMAGE" -c 'cd /srv/models && find . -mindepth 2 -maxdepth 2 -type d | sort -V')
want=$(for v in "${SHIPPED[@]}"; do echo "./$v"; done)
[ "$got" = "$want" ] || fail "the image's /srv/models holds [$got], the allow-list says [$want]"
ok "the image ships exactly the allow-listed versions: ${SHIPPED[*]}"
# The version unpinned requests get: the promoted one (models/<name>/default.json, shipped when there), else the newest.
NAME=${SHIPPED[-1]%/*} VERSION=${SHIPPED[-1]#*/}
if [ -f "models/$NAME/default.json" ]; then
    VERSION=$("$PY" -c 'import json, sys; print(int(json.load(open(sys.argv[1]))["version"]))' "models/$NAME/default.json")
    case " ${SHIPPED[*]} " in *" $NAME/$VERSION "*) ;; *) fail "models/$NAME/default.json promotes version $VERSION, which does not ship" ;; esac
fi
ONNX=$ROOT/models/$NAME/$VERSION/model.onnx

# ---- 5. run it: a named registry volume, REST, gRPC, non-root, health check, hot reload, SIGTERM ---------------
SERVER="$PREFIX-server" VOLUME="$PREFIX-models"
podman volume create "$VOLUME" >/dev/null
t0=$SECONDS
podman run -d --name "$SERVER" --network host -v "$VOLUME:/srv/models:ro" \
    -e MPRBFN_HOST=127.0.0.1 -e MPRBFN_HTTP_PORT=$HTTP -e MPRBFN_GRPC_PORT=$GRPC -e MPRBFN_POLL_INTERVAL_S=1 \
    "$SERVER_IMAGE" --threads 2 >/dev/null 2>"$WORK/server-run.err" || fail "podman run: $(cat "$WORK/server-run.err")"
check wait-ready --rest "http://127.0.0.1:$HTTP" --timeout 90
ok "server container ready $((SECONDS - t0)) s after start (flags after the image name reach mp-rbfn serve)"
answer=$(curl -sf --max-time 20 "127.0.0.1:$HTTP/v1/trajectories" -H 'content-type: application/json' \
    -d '{"queries": [[10, 0, 30, 2, 0.16]]}') || fail "the README's curl got no 200"
echo "$answer" | "$PY" -c 'import json, sys; b = json.load(sys.stdin); t = b["trajectories"]; assert (len(t), len(t[0]), len(t[0][0])) == (1, 31, 5) and b["in_domain"] == [True], b' \
    || fail "the README's curl: unexpected answer ${answer:0:300}"
ok "the README's curl: one trajectory of 31 x 5, in domain"
check predict --rest "http://127.0.0.1:$HTTP" --grpc "127.0.0.1:$GRPC" --onnx "$ONNX" --version "$VERSION"
users=$(podman top "$SERVER" huser | tail -n +2 | sort -u | tr '\n' ' ')
[ "$users" = "10001 " ] || fail "the server's processes run as host uid(s) $users, expected 10001"
[ "$(podman exec "$SERVER" id -u)" = 10001 ] || fail "exec in the container is not uid 10001"
ok "non-root: every process of the container runs as uid 10001"
# podman runs the image's HEALTHCHECK command on request (its timer needs systemd, absent here; hence the
# "unable to get systemd connection" messages podman logs, which are harmless)
timeout 30 podman healthcheck run "$SERVER" >"$WORK/health.log" 2>&1 || fail "the HEALTHCHECK command fails: $(cat "$WORK/health.log")"
ok "the HEALTHCHECK command passes (podman healthcheck run: exit 0, healthy)"
seeded=$(podman exec "$SERVER" sh -c 'cd /srv/models && find . -mindepth 2 -maxdepth 2 -type d | sort -V; stat -c %u "$0"' "/srv/models/$NAME/$VERSION")
[ "$seeded" = "$(printf '%s\n10001' "$want")" ] || fail "the volume was not seeded from the image: $seeded"
ok "the empty named volume was seeded from the image (${SHIPPED[*]}, owned by 10001), mounted read-only"
# Publish into the volume as the trainer would (the registry's atomic publish, uid 10001, another container):
# the same ONNX as a new version; the running server must switch to it without a restart.
new=$(timeout 60 podman run --rm --network none --no-healthcheck -v "$VOLUME:/srv/models" --entrypoint python "$SERVER_IMAGE" -c '
import sys
from mp_rbfn.service.registry import Registry, publish
name, version = sys.argv[1], int(sys.argv[2])
old = Registry("/srv/models").load(name, version)
manifest = {k: v for k, v in old.manifest.items() if k not in ("name", "version", "sha256", "created_at")}
print(publish("/srv/models", name, old.onnx_bytes, manifest).version)' "$NAME" "$VERSION") || fail "publishing into the volume"
# (pinned: publishing does not change a promoted default)
check wait-ready --rest "http://127.0.0.1:$HTTP" --timeout 30 --version "$new" --pin
check predict --rest "http://127.0.0.1:$HTTP" --grpc "127.0.0.1:$GRPC" --onnx "$ONNX" --version "$new" --pin --count 50
ok "hot reload: version $new published into the mounted volume is served without a restart"
check drain --rest "http://127.0.0.1:$HTTP" --container "$SERVER" --grace "$GRACE" --queries 100000
grep -q "Traceback" <(podman logs "$SERVER" 2>&1) && { podman logs "$SERVER" 2>&1 | tail -n 30 >&2; fail "a traceback in the server's log"; }
podman rm "$SERVER" >/dev/null 2>&1
ok "SIGTERM drained and exited 0; no traceback in the log"

# ---- 6. docker/docker-compose.yml: `server`, then `scale` (nginx + 2 replicas) ---------------------------------
if [ -n "${NGINX_JOB:-}" ]; then
    wait "$NGINX_JOB" || { tail -n 20 "$WORK/mmdebstrap-nginx.log" >&2; fail "mmdebstrap of the nginx stand-in"; }
    NGINX_JOB=""
    mv "$CACHE/nginx-trixie.tar.partial.tar" "$CACHE/nginx-trixie.tar"
fi
if ! podman image exists "$NGINX_IMAGE"; then
    step 120 import-nginx podman import --change 'CMD ["nginx", "-g", "daemon off;"]' --change 'STOPSIGNAL SIGQUIT' \
        "$CACHE/nginx-trixie.tar" "$NGINX_IMAGE"
    CREATED_IMAGES+=("$NGINX_IMAGE")
fi
PROJECT="$PREFIX-compose"
check compose --out "$WORK/compose" --project "$PROJECT" --server-image "$SERVER_IMAGE" --nginx-image "$NGINX_IMAGE" \
    --server-ports "$HTTP,$GRPC" --replica-ports "$R1_HTTP,$R1_GRPC" "$R2_HTTP,$R2_GRPC" --nginx-ports "$NGINX_HTTP,$NGINX_GRPC"
COMPOSE_PROJECTS+=("$PROJECT")
compose() { timeout --kill-after=10 300 "$COMPOSE" -f "$WORK/compose/compose.yml" -p "$PROJECT" "$@"; }
t0=$SECONDS
compose up -d server >"$WORK/compose-server.log" 2>&1 || { tail -n 30 "$WORK/compose-server.log" >&2; fail "compose up server"; }
check wait-ready --rest "http://127.0.0.1:$HTTP" --timeout 90
check predict --rest "http://127.0.0.1:$HTTP" --grpc "127.0.0.1:$GRPC" --onnx "$ONNX" --version "$VERSION" --count 50
compose down -t "$GRACE" >>"$WORK/compose-server.log" 2>&1 || fail "compose down (server)"
ok "compose profile server: up, ready, REST and gRPC equal the bare model, down in $((SECONDS - t0)) s"
t0=$SECONDS
compose --profile scale up -d nginx >"$WORK/compose-scale.log" 2>&1 || { tail -n 30 "$WORK/compose-scale.log" >&2; fail "compose --profile scale up nginx"; }
for port in "$R1_HTTP" "$R2_HTTP" "$NGINX_HTTP"; do check wait-ready --rest "http://127.0.0.1:$port" --timeout 90; done
check balance --rest "http://127.0.0.1:$NGINX_HTTP" --grpc "127.0.0.1:$NGINX_GRPC" --onnx "$ONNX" --version "$VERSION" \
    --count 50 --replica "http://127.0.0.1:$R1_HTTP" --replica "http://127.0.0.1:$R2_HTTP"
compose --profile scale down -v -t "$GRACE" >>"$WORK/compose-scale.log" 2>&1 || fail "compose down (scale)"
ok "compose profile scale: nginx + 2 replicas, REST and gRPC through nginx, down in $((SECONDS - t0)) s"

# ---- 7. the trainer image (opt-in): generate -> train -> publish into the shared volume -> the server switches ---
if [ "$TRAINER" = 1 ]; then
    TORCH_ARGS=()
    wheels=${MPRBFN_TORCH_FIND_LINKS:-}
    if [ -z "$wheels" ] && compgen -G "/opt/wheels/torch-2.13.0*.whl" >/dev/null; then wheels=/opt/wheels; fi
    if [ -n "$wheels" ]; then
        TORCH_ARGS=(-v "$wheels:/torch-wheels:ro" --build-arg TORCH_FIND_LINKS=/torch-wheels)
        say "trainer: torch from the local wheel directory $wheels (TORCH_FIND_LINKS)"
    else
        say "trainer: torch from the Dockerfile's default TORCH_INDEX_URL"
    fi
    CREATED_IMAGES+=("$TRAINER_IMAGE")
    t0=$SECONDS
    step 1800 trainer-build nice -n 5 "${BUILD[@]}" "${TORCH_ARGS[@]}" -f docker/trainer.Dockerfile -t "$TRAINER_IMAGE" .
    size=$(podman image inspect --format '{{.Size}}' "$TRAINER_IMAGE")
    ok "trainer image built in $((SECONDS - t0)) s: $((size / 1000000)) MB ($(((size - base_size) / 1000000)) MB over the base)"
    SHARED="$PREFIX-shared-models" DATA="$PREFIX-data"
    podman volume create "$SHARED" >/dev/null && podman volume create "$DATA" >/dev/null
    podman run -d --name "$SERVER" --network host -v "$SHARED:/srv/models:ro" -e MPRBFN_HOST=127.0.0.1 \
        -e MPRBFN_HTTP_PORT=$HTTP -e MPRBFN_GRPC_PORT=$GRPC -e MPRBFN_POLL_INTERVAL_S=1 "$SERVER_IMAGE" --threads 1 >/dev/null 2>"$WORK/server-run.err" || fail "podman run: $(cat "$WORK/server-run.err")"
    check wait-ready --rest "http://127.0.0.1:$HTTP" --timeout 90 --version "$VERSION"
    t0=$SECONDS
    step 1200 trainer-run nice -n 5 podman run --rm --name "$PREFIX-trainer" --network none --init \
        -v "$DATA:/work/data" -v "$SHARED:/srv/models" --entrypoint sh "$TRAINER_IMAGE" -c '
        mp-rbfn generate --out /work/data/ds --v0 8 8 --delta0 0 0 --thetaf -0.16 0.16 --workers 2 --no-progress \
        && mp-rbfn train --data /work/data/ds --out /work/data/run --epochs 3 --batch-size 256 \
        && mp-rbfn publish /work/data/run --models-dir /srv/models'
    grep -E "feasible:|this run:|^wrote|^published" "$WORK/trainer-run.log" | sed "s/^/    trainer: /"
    trained=$(podman run --rm --network none --no-healthcheck -v "$SHARED:/srv/models:ro" --entrypoint sh "$SERVER_IMAGE" \
        -c "ls /srv/models/$NAME | grep -x '[0-9]*' | sort -n | tail -n 1")
    [ "$trained" -gt "$VERSION" ] || fail "the trainer published no new version into the shared volume"
    check wait-ready --rest "http://127.0.0.1:$HTTP" --timeout 30 --version "$trained" --pin
    mountpoint=$(podman volume inspect --format '{{.Mountpoint}}' "$SHARED")
    check predict --rest "http://127.0.0.1:$HTTP" --grpc "127.0.0.1:$GRPC" --onnx "$mountpoint/$NAME/$trained/model.onnx" \
        --version "$trained" --pin --count 50
    timeout 60 podman stop -t "$GRACE" "$SERVER" >/dev/null 2>&1 && podman rm "$SERVER" >/dev/null 2>&1
    ok "trainer: generate -> train -> publish (version $trained) in $((SECONDS - t0)) s; the running server switched to it"
else
    say "trainer image not built (MPRBFN_SMOKE_TRAINER=1 builds and runs it)"
fi

say "all checks passed in $((SECONDS - STARTED)) s"
echo "smoke: $PASSED passed, 0 failed"
