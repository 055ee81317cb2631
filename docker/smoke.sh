#!/usr/bin/env bash
# Smoke test of the Docker image, built and run for real: docker where an engine answers, else
# podman (installed with apt when missing). Run from anywhere, as root for podman:
#   bash docker/smoke.sh [OBJ_DIR]      (default: walking-cat from ../shared/data beside the
#                                        checkout, or $MESHWAVE_SHARED_DATA; a generated sample
#                                        animation when absent)
# It builds docker/Dockerfile, starts the image as docker/compose.yaml does (read-only root,
# tmpfs /tmp, no-new-privileges) but listening on a non-default MESHWAVE_PORT, uploads a real
# sequence, waits for its job, and fails unless: the job is done, no worker had to compile the
# codec kernels (the ones compiled into the image were used), the HEALTHCHECK passes on the
# configured port, and the server runs as a non-root user.
#
# With podman on a machine with no registry (only Debian's mirror and PyPI), the base image is
# made with debootstrap: Debian 12's python3.11 in a venv first on PATH stands in for
# python:3.11-slim (kept as localhost/pybase:bookworm for later runs). Other workarounds here:
# root may lack CAP_SYS_RESOURCE (podman's default rlimits fail), cgroups may be in a hybrid
# layout (crun refuses, runc works), and HEALTHCHECK needs the docker image format. These go in
# a private containers.conf (CONTAINERS_CONF), not the machine's.
set -euo pipefail
SRC=$(cd "$(dirname "$0")/.." && pwd)
W=${SMOKE_WORKDIR:-${TMPDIR:-/tmp}/meshwave-smoke}
PORT=${SMOKE_PORT:-18999}
IN_PORT=8080 # not the default 8000: the HEALTHCHECK must follow MESHWAVE_PORT
KEY=smoke-key-$RANDOM$RANDOM
NAME=meshwave-smoke-$$
IMAGE=localhost/meshwave:smoke
B=http://127.0.0.1:$PORT
mkdir -p "$W"
t_start=$SECONDS
say() { echo "smoke: $* ($((SECONDS - t_start)) s)"; }

if docker info >/dev/null 2>&1; then
  ENGINE=docker
  BASE=${PYTHON_IMAGE:-python:3.11-slim}
  BUILD_OPTS=()
else
  ENGINE=podman
  export DEBIAN_FRONTEND=noninteractive
  if ! command -v podman >/dev/null || ! command -v debootstrap >/dev/null; then
    say "installing podman"
    apt-get update -qq && apt-get install -y -qq podman buildah runc debootstrap curl >/dev/null
  fi
  N=$(ulimit -Hn)
  P=$(ulimit -Hu)
  if [ "$P" = unlimited ] || [ "$P" -gt 32768 ]; then P=32768; fi
  export CONTAINERS_CONF=$W/containers.conf
  cat >"$CONTAINERS_CONF" <<CONF
[containers]
default_ulimits = ["nofile=$N:$N", "nproc=$P:$P"]
[engine]
runtime = "runc"
cgroup_manager = "cgroupfs"
events_logger = "file"
CONF
  BASE=${PYTHON_IMAGE:-localhost/pybase:bookworm}
  BUILD_OPTS=(--format docker)
  if [ "$BASE" = localhost/pybase:bookworm ] && ! podman image exists "$BASE"; then
    say "making the base image with debootstrap"
    # the Debian mirror apt uses on this machine
    MIRROR=$(python3 - <<'PY'
import glob, re
for f in glob.glob("/etc/apt/sources.list.d/*.sources"):  # deb822 stanzas
    for st in open(f).read().split("\n\n"):
        if re.search(r"^Suites:.*\bbookworm\b", st, re.M) and not re.search(r"^Enabled:\s*no", st, re.M):
            m = re.search(r"^URIs:\s*(\S+)", st, re.M)
            if m and "security" not in m.group(1): print(m.group(1)); raise SystemExit
for f in ["/etc/apt/sources.list"] + glob.glob("/etc/apt/sources.list.d/*.list"):
    try: lines = open(f).read().splitlines()
    except OSError: continue
    for line in lines:
        m = re.match(r"deb\s+(?:\[[^]]*\]\s+)?(\S+)\s+bookworm\s", line)
        if m and "security" not in m.group(1): print(m.group(1)); raise SystemExit
PY
)
    MIRROR=${MIRROR:-http://deb.debian.org/debian}
    R=$W/rootfs
    rm -rf "$R"
    debootstrap --variant=minbase --include=python3,python3-pip,python3-venv,ca-certificates,passwd \
      bookworm "$R" "$MIRROR" >"$W/debootstrap.log" 2>&1 || { tail -20 "$W/debootstrap.log"; exit 1; }
    cp /usr/local/share/ca-certificates/*.crt "$R/usr/local/share/ca-certificates/" 2>/dev/null || true
    chroot "$R" update-ca-certificates >/dev/null 2>&1
    chroot "$R" python3 -m venv /opt/venv
    if [ -f /etc/pip.conf ]; then cp /etc/pip.conf "$R/etc/pip.conf"; fi
    rm -rf "$R"/var/cache/apt/archives/*.deb "$R"/var/lib/apt/lists/*
    tar -C "$R" -c . | podman import -q \
      --change 'ENV PATH=/opt/venv/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
      --change 'ENV VIRTUAL_ENV=/opt/venv' --change 'ENV LANG=C.UTF-8' --change 'CMD ["python3"]' \
      - "$BASE" >/dev/null
    rm -rf "$R"
  fi
fi
say "engine $ENGINE, base image $BASE"

# the input: a real sequence as a zip of its OBJ frames
DATA=${MESHWAVE_SHARED_DATA:-$(dirname "$SRC")/shared/data}
OBJS=${1:-$DATA/walking-cat}
if [ -d "$OBJS" ]; then
  (cd "$OBJS" && python3 -c 'import glob, sys, zipfile
with zipfile.ZipFile(sys.argv[1], "w") as z:
    [z.write(f) for f in sorted(glob.glob("*.obj"))]' "$W/frames.zip")
  INPUT="$OBJS"
else
  (cd "$SRC" && python3 -c 'import sys
from codec.io import write_animation
from codec.sample import sample_animation
write_animation(sample_animation(frames=24), sys.argv[1])' "$W/frames.zip")
  INPUT="the built-in sample ($OBJS is absent)"
fi

t0=$SECONDS
old_image=$($ENGINE image inspect -f '{{.Id}}' "$IMAGE" 2>/dev/null || true)
$ENGINE build -q "${BUILD_OPTS[@]}" --network host -f "$SRC/docker/Dockerfile" \
  --build-arg PYTHON_IMAGE="$BASE" -t "$IMAGE" "$SRC" >"$W/build.log" 2>&1 || {
  tail -40 "$W/build.log"
  exit 1
}
say "image built in $((SECONDS - t0)) s"
new_image=$($ENGINE image inspect -f '{{.Id}}' "$IMAGE")
if [ -n "$old_image" ] && [ "$old_image" != "$new_image" ]; then
  $ENGINE rmi "$old_image" >/dev/null 2>&1 || true # the previous smoke image, not its cache
fi

# podman without systemd complains (harmlessly) about healthcheck timers: engine noise goes
# to engine.log, shown on failure
cleanup() { $ENGINE rm -f -v "$NAME" >>"$W/engine.log" 2>&1 || true; }
trap cleanup EXIT
$ENGINE run -d --name "$NAME" -p "127.0.0.1:$PORT:$IN_PORT" \
  -e MESHWAVE_API_KEYS="$KEY" -e MESHWAVE_PORT="$IN_PORT" -e MESHWAVE_WORKERS=1 \
  --read-only --tmpfs /tmp --security-opt no-new-privileges "$IMAGE" >"$W/engine.log" 2>&1 || {
  cat "$W/engine.log"
  exit 1
}
logs() {
  $ENGINE logs "$NAME" 2>&1 | tail -40
  grep -v systemd "$W/engine.log" | tail -5
}
fail() {
  echo "smoke: FAILED: $*"
  logs
  exit 1
}
for _ in $(seq 90); do
  curl -fsS --max-time 2 "$B/healthz" >/dev/null 2>&1 && break
  [ "$($ENGINE inspect -f '{{.State.Running}}' "$NAME")" = true ] || fail "the container exited"
  sleep 1
done
curl -fsS --max-time 2 "$B/healthz" >/dev/null || fail "no answer on /healthz after 90 s"
say "server up"

t0=$SECONDS
ID=$(curl -fsS --max-time 60 -H "Authorization: Bearer $KEY" -F file=@"$W/frames.zip" -F kg=0.3 \
  "$B/v1/animations" | python3 -c 'import json, sys; print(json.load(sys.stdin)["id"])') ||
  fail "upload refused"
st=queued
for _ in $(seq 480); do
  st=$(curl -fsS --max-time 10 -H "Authorization: Bearer $KEY" "$B/v1/animations/$ID" |
    python3 -c 'import json, sys; print(json.load(sys.stdin)["status"])')
  case $st in done | failed) break ;; esac
  sleep 0.5
done
job_s=$((SECONDS - t0))
[ "$st" = done ] || fail "job $ID ended $st"
say "job on $INPUT: $st after $job_s s"
if $ENGINE logs "$NAME" 2>&1 | grep -q "compiled the codec's kernels"; then
  fail "a worker compiled the codec kernels: the image's compiled cache was not used"
fi
# the level-0 stream decodes on the server too (the image's full decode path)
curl -fsS --max-time 60 -H "Authorization: Bearer $KEY" -o "$W/decoded.glb" \
  "$B/v1/animations/$ID/decoded?format=glb&levels=0" || fail "server-side decode failed"
# the image's own HEALTHCHECK command, run in the container (docker has no `healthcheck run`)
mapfile -t HC_ARGV < <($ENGINE image inspect "$IMAGE" | python3 -c 'import json, sys
d = json.load(sys.stdin)[0]
hc = d.get("Config", {}).get("Healthcheck") or d.get("Healthcheck") or {}  # docker | podman
t = hc.get("Test") or []
assert t[:1] == ["CMD"], f"no HEALTHCHECK in exec form: {t}"
print("\n".join(t[1:]))')
[ "${#HC_ARGV[@]}" -gt 0 ] || fail "the image has no HEALTHCHECK"
$ENGINE exec "$NAME" "${HC_ARGV[@]}" || fail "HEALTHCHECK failed (port $IN_PORT)"
say "healthcheck passes on MESHWAVE_PORT=$IN_PORT"
uid=$($ENGINE exec "$NAME" id -u)
[ "$uid" != 0 ] || fail "the server runs as root"
say "runs as uid $uid, read-only root"
$ENGINE stop -t 10 "$NAME" >>"$W/engine.log" 2>&1
say "passed"
