#!/usr/bin/env bash
# Build docker/Dockerfile for real where there is no Docker engine and no registry, then
# smoke-run the image. buildah builds it (`buildah bud --isolation chroot`, RUN steps included)
# on a Debian base made locally with debootstrap, since no public FROM image can be pulled; the
# image then runs under `buildah run --isolation chroot` (host network) because podman/crun
# cannot run containers on this machine kind (hybrid cgroups).
#
#   docker/build-check.sh          # as root; several minutes the first time
#
# The Dockerfile is built as it is, only through its build arguments: BASE_IMAGE (the local
# base), PIP_FIND_LINKS (the folder holding the torch CPU wheel, mounted into the build) and
# TORCH_INDEX_URL (PyPI, for torch's own dependencies: download.pytorch.org is out of reach).
# Checks, each one line (ok / FAIL): the image config (user, entrypoint, health check), the
# non-root user, CPU torch, `d2t2 --help`, the PostgreSQL driver, an `mlflow server` answering
# /health (and the image's health check against it), `d2t2 run frozenlake-d2t2 --smoke` logged
# and registered to that server, `d2t2 worker --once` evaluating the registered version,
# `ray start --head` + `ray status` + `ray health-check`, and `d2t2 sweep smoke --address auto`
# on a Ray head in the image. Exit 0 when every check passed, 1 when one failed, 2 when the
# build could not be attempted.
#
# Environment (all optional):
#   D2T2_BUILD_CACHE  where the base rootfs tarball and the logs are kept
#                     (default ~/.cache/d2t2-build-check); the base image and buildah's layer
#                     cache live in buildah's own storage, so a rerun rebuilds only what changed
#   D2T2_WHEELS       the folder with torch-2.13.0+cpu (default: $PIP_FIND_LINKS, else pip's
#                     configured find-links)
#   DEBIAN_MIRROR     (default http://deb.debian.org/debian)
#   D2T2_EXTRA_CA     a folder of extra CA certificates (*.crt) the base trusts, as the host does
#                     (default /usr/local/share/ca-certificates): where https leaves through a
#                     TLS-inspecting proxy, as here, pip in the build needs the proxy's CA
#   TORCH_INDEX_URL   (default https://pypi.org/simple)
#   D2T2_CHECK_IMAGE  tag of the built image (default localhost/d2t2:0.1.0)

set -uo pipefail

ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
CACHE=${D2T2_BUILD_CACHE:-$HOME/.cache/d2t2-build-check}
MIRROR=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
TORCH_INDEX_URL=${TORCH_INDEX_URL:-https://pypi.org/simple}
IMAGE=${D2T2_CHECK_IMAGE:-localhost/d2t2:0.1.0}
TORCH_VERSION=2.13.0
# Debian 12's python3 is 3.11, the Python of the project's torch wheel (cp311) and of the
# default python:3.11 base. ca-certificates: pip needs it for https (python:*-slim has it too).
SUITE=bookworm
BASE_PACKAGES=python3,python3-venv,ca-certificates
EXTRA_CA=${D2T2_EXTRA_CA:-/usr/local/share/ca-certificates}
shopt -s nullglob
extra_cas=("$EXTRA_CA"/*.crt)
shopt -u nullglob
# The rootfs tarball depends on the suite and packages only; the base image on the CAs too.
TAR_KEY=$(printf '%s %s' "$SUITE" "$BASE_PACKAGES" | sha256sum | cut -c1-12)
BASE_KEY=$({
    echo "$TAR_KEY"
    [ ${#extra_cas[@]} = 0 ] || cat "${extra_cas[@]}"
} | sha256sum | cut -c1-12)
BASE_IMAGE=localhost/d2t2-base:$SUITE-$BASE_KEY
BASE_TAR=$CACHE/base-$SUITE-$TAR_KEY.tar
LOGS=$CACHE/logs

failures=0
started=$SECONDS

say() { printf '%s\n' "$*"; }
stop() {
    say "build-check: $*" >&2
    exit 2
}
elapsed() { printf '%ss' "$((SECONDS - $1))"; }

# --- prerequisites ---------------------------------------------------------------------------

[ "$(id -u)" = 0 ] || stop "needs root (buildah's storage and debootstrap): run it with sudo"
if ! command -v buildah >/dev/null || ! command -v debootstrap >/dev/null; then
    command -v apt-get >/dev/null || stop "buildah and debootstrap are missing and there is no apt-get"
    say "installing buildah and debootstrap (apt-get)"
    { apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q buildah debootstrap; } \
        >/dev/null 2>&1 || stop "apt-get install buildah debootstrap failed"
fi

WHEELS=${D2T2_WHEELS:-${PIP_FIND_LINKS:-}}
if [ -z "$WHEELS" ] && command -v pip >/dev/null; then
    WHEELS=$(pip config get global.find-links 2>/dev/null || true)
fi
WHEELS=${WHEELS%% *} # pip allows several, space-separated: the first is the wheel folder here
WHEELS=${WHEELS#file://}
shopt -s nullglob
torch_wheels=("$WHEELS"/torch-"$TORCH_VERSION"+cpu-cp311-*.whl)
shopt -u nullglob
if [ -z "$WHEELS" ] || [ ${#torch_wheels[@]} = 0 ]; then
    stop "no torch-$TORCH_VERSION+cpu cp311 wheel in '${WHEELS:-<unset>}': set D2T2_WHEELS to its folder"
fi

mkdir -p "$CACHE" "$LOGS"
rm -f "$LOGS"/*.log

say "d2t2 build-check $(date -u +%Y-%m-%dT%H:%MZ) ($(buildah --version | cut -d' ' -f1-3))"
say "  repository    $ROOT ($(git -C "$ROOT" rev-parse --short HEAD 2>/dev/null || echo 'no git'))"
say "  torch wheel   ${torch_wheels[0]}"
say "  logs          $LOGS"

# The host's extra CAs into the system store (what Python's ssl and pip >= 24.2 read) and pip's
# own setting for the venv's first, older pip, which reads only its certifi bundle otherwise.
add_extra_cas() {
    [ ${#extra_cas[@]} = 0 ] && return 0
    buildah copy "$1" "${extra_cas[@]}" /usr/local/share/ca-certificates/ &&
        buildah run --isolation chroot "$1" -- update-ca-certificates &&
        buildah run --isolation chroot "$1" -- sh -c \
            'printf "[global]\ncert = /etc/ssl/certs/ca-certificates.crt\n" >/etc/pip.conf'
}

# --- the base image --------------------------------------------------------------------------

if buildah inspect --type image "$BASE_IMAGE" >/dev/null 2>&1; then
    say "base   cached  $BASE_IMAGE"
else
    t0=$SECONDS
    if [ ! -s "$BASE_TAR" ]; then
        rootfs=$CACHE/rootfs.partial
        rm -rf "$rootfs"
        debootstrap --variant=minbase --include="$BASE_PACKAGES" "$SUITE" "$rootfs" "$MIRROR" \
            >"$LOGS/debootstrap.log" 2>&1 || {
            tail -n 20 "$LOGS/debootstrap.log"
            stop "debootstrap $SUITE failed (log: $LOGS/debootstrap.log)"
        }
        # What python:*-slim leaves out as well: package lists and downloaded .debs.
        rm -rf "$rootfs"/var/lib/apt/lists/* "$rootfs"/var/cache/apt/archives/*.deb
        tar -C "$rootfs" --numeric-owner -cf "$BASE_TAR.partial" . || stop "could not write $BASE_TAR"
        mv "$BASE_TAR.partial" "$BASE_TAR"
        rm -rf "$rootfs"
        made="debootstrap $SUITE"
    else
        made="from $BASE_TAR"
    fi
    ctr=$(buildah from scratch) || stop "buildah from scratch failed"
    {
        buildah add "$ctr" "$BASE_TAR" / &&
            buildah config --env PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
                --env LANG=C.UTF-8 --cmd /bin/bash "$ctr" &&
            add_extra_cas "$ctr" &&
            buildah commit --rm "$ctr" "$BASE_IMAGE"
    } >"$LOGS/base.log" 2>&1 || {
        buildah rm "$ctr" >/dev/null 2>&1
        stop "importing the base failed (log: $LOGS/base.log)"
    }
    say "base   made    $BASE_IMAGE ($made, $(elapsed "$t0"))"
fi

# --- the image -------------------------------------------------------------------------------

t0=$SECONDS
# --layers keeps each step's result, so a rerun starts at the first step whose inputs changed;
# --format docker keeps the HEALTHCHECK (the OCI format has no field for it); --force-rm drops
# the container of a failed step too.
if ! buildah bud --isolation chroot --layers --force-rm --format docker \
    -f "$ROOT/docker/Dockerfile" -t "$IMAGE" \
    --build-arg BASE_IMAGE="$BASE_IMAGE" \
    --build-arg TORCH_INDEX_URL="$TORCH_INDEX_URL" \
    --build-arg PIP_FIND_LINKS=/wheels \
    --volume "$WHEELS:/wheels:ro" \
    "$ROOT" >"$LOGS/build.log" 2>&1; then
    tail -n 30 "$LOGS/build.log"
    say "image  FAIL    buildah bud (log: $LOGS/build.log)"
    exit 1
fi
size=$(buildah images --format '{{.Size}}' "$IMAGE" | head -n 1)
say "image  built   $IMAGE, $size ($(elapsed "$t0"))"

# --- smoke runs ------------------------------------------------------------------------------

ctr=""
server_pid=""
cleanup() {
    if [ -n "$server_pid" ]; then
        # The whole session: `mlflow server` leaves its uvicorn child running when it is stopped.
        kill -TERM -- "-$server_pid" 2>/dev/null
        sleep 3
        kill -KILL -- "-$server_pid" 2>/dev/null
        wait "$server_pid" 2>/dev/null
    fi
    [ -n "$ctr" ] && buildah rm "$ctr" >/dev/null 2>&1
}
trap cleanup EXIT
ctr=$(buildah from "$IMAGE") || stop "buildah from $IMAGE failed"

free_port() { python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }
MLFLOW_PORT=$(free_port)
SERVER=http://127.0.0.1:$MLFLOW_PORT

# The container's command, as the image's user (buildah run takes USER from the image config),
# in its working directory, with its environment plus the server's address.
in_image() { buildah run --isolation chroot --env MLFLOW_TRACKING_URI="$SERVER" "$ctr" -- "$@"; }

# check NAME COMMAND...: one line, ok or FAIL, with the command's last lines on failure.
n=0
check() {
    local name=$1 t0=$SECONDS log
    shift
    n=$((n + 1))
    log=$LOGS/$(printf '%02d' "$n")-${name//[^A-Za-z0-9]/_}.log
    if "$@" >"$log" 2>&1; then
        say "ok     $name ($(elapsed "$t0"))"
    else
        failures=$((failures + 1))
        say "FAIL   $name ($(elapsed "$t0"), log: $log)"
        tail -n 15 "$log" | sed 's/^/       | /'
    fi
}

# expect PATTERN COMMAND...: COMMAND succeeds and its output (kept in the check's log) has a line
# matching the extended regex PATTERN.
expect() {
    local pattern=$1 out rc
    shift
    out=$("$@" 2>&1)
    rc=$?
    say "$out"
    [ "$rc" = 0 ] && grep -E "$pattern" <<<"$out" >/dev/null
}

image_config() {
    local user entrypoint health
    user=$(buildah inspect --type image --format '{{.Docker.Config.User}}' "$IMAGE")
    entrypoint=$(buildah inspect --type image --format '{{.Docker.Config.Entrypoint}}' "$IMAGE")
    health=$(buildah inspect --type image --format '{{.Docker.Config.Healthcheck}}' "$IMAGE")
    say "user=$user entrypoint=$entrypoint healthcheck=$health"
    [[ $user == 1000:1000 ]] && [[ $entrypoint == "[d2t2]" ]] && [[ $health == *healthcheck.py* ]]
}
runs_as_d2t2() {
    in_image id
    [ "$(in_image id -un)" = d2t2 ] && [ "$(in_image id -u)" = 1000 ]
}
cpu_torch() {
    local version
    version=$(in_image python -c 'import torch; print(torch.__version__)') || return 1
    say "torch $version"
    [[ $version == "$TORCH_VERSION+cpu" ]]
}
cli_help() { expect '^usage: d2t2' in_image d2t2 --help; }
mlflow_health() {
    # In a session of its own (setsid execs in place here: $! is its id), so that cleanup can
    # stop everything the server starts.
    setsid buildah run --isolation chroot "$ctr" -- mlflow server \
        --backend-store-uri sqlite:////data/mlflow.db --artifacts-destination /data/mlartifacts \
        --host 127.0.0.1 --port "$MLFLOW_PORT" --workers 1 >"$LOGS/mlflow-server.log" 2>&1 &
    server_pid=$!
    # A fresh database is migrated first: that alone takes a minute on a busy 2-core machine.
    for _ in $(seq 300); do
        if [ "$(curl -fsS "$SERVER/health" 2>/dev/null)" = OK ]; then
            say "$SERVER/health: OK"
            return 0
        fi
        kill -0 "$server_pid" 2>/dev/null || break
        sleep 1
    done
    tail -n 20 "$LOGS/mlflow-server.log"
    return 1
}
smoke_run() {
    expect '^registered model frozenlake-d2t2 version 1$' \
        in_image d2t2 run frozenlake-d2t2 --smoke --no-progress
}
worker_once() {
    # Evaluated by this pass (not "already evaluated"), and the result is on the version's tags.
    expect '^frozenlake-d2t2 v1: done, ' in_image d2t2 worker --once --no-progress &&
        expect '^frozenlake-d2t2 +v1 .* done ' in_image d2t2 models list
}
# on_ray_head CPUS COMMAND: COMMAND in the image beside a Ray head of its own, started first and
# stopped after, in one container command so that nothing `ray start` leaves running outlives it.
# With a token, as docker/compose.yaml runs it: Ray 2.61 starts no cluster without one.
on_ray_head() {
    local cpus=$1 gcs dashboard client token
    shift
    gcs=$(free_port) dashboard=$(free_port) client=$(free_port)
    token=$(openssl rand -hex 32)
    in_image env RAY_ADDRESS="127.0.0.1:$gcs" RAY_AUTH_MODE=token RAY_AUTH_TOKEN="$token" \
        bash -c "ray start --head --port=$gcs \
        --dashboard-port=$dashboard --ray-client-server-port=$client --num-cpus=$cpus \
        --disable-usage-stats && $*; rc=\$?; ray stop --force; exit \$rc"
}
ray_head() {
    # ray health-check is what compose's ray-head and ray-worker health checks run.
    on_ray_head 1 'ray status && ray health-check'
}
ray_sweep() {
    # As docs/deploy.md has it: `d2t2 sweep smoke --address auto` from a cluster node.
    expect '^mlflow parent run ' on_ray_head 2 'd2t2 sweep smoke --address auto'
}

check "image config: user 1000, entrypoint d2t2, health check" image_config
check "runs as the non-root user d2t2 (uid 1000)" runs_as_d2t2
check "torch is the $TORCH_VERSION CPU build" cpu_torch
check "d2t2 --help" cli_help
check "the MLflow server's PostgreSQL driver loads (psycopg 3, which SQLAlchemy 2.1 reads postgresql:// with)" \
    in_image python -c 'import psycopg; print(psycopg.__version__)'
check "mlflow server answers /health" mlflow_health
check "image health check against the server" in_image python /opt/d2t2/healthcheck.py
check "d2t2 run frozenlake-d2t2 --smoke (logged and registered on the server)" smoke_run
check "d2t2 worker --once evaluates frozenlake-d2t2 v1" worker_once
check "ray start --head + ray status + ray health-check" ray_head
check "d2t2 sweep smoke --address auto on a Ray head" ray_sweep

say "$n checks, $failures failed, $(elapsed "$started") in all; image $IMAGE $size"
[ "$failures" = 0 ]
