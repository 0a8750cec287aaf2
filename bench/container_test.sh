#!/usr/bin/env bash
# Container check: build the service image with podman (no Docker engine, no image registry here) and
# drive the running container over HTTP. Run by .ci/run; about 1-1.5 minutes warm, ~3 minutes cold.
#
#   bash bench/container_test.sh            # build, run, check, report size + cold start, clean up
#   MMP_CT_KEEP_IMAGE=0 bash bench/container_test.sh   # also remove the service image afterwards
#
# What it does (every step bounded by a timeout):
#  1. apt-get installs podman, runc and debootstrap when missing (the only reason it may SKIP: if
#     that fails, it prints "SKIP container test: ..." and exits 0).
#  2. Writes a containers.conf (runtime runc, explicit nofile/nproc ulimits: plain podman fails on
#     this kind of machine on cgroups and ulimits) and points CONTAINERS_CONF at it.
#  3. The base image localhost/mmp-base:bookworm-py311, made once (kept; skipped when it exists):
#     debootstrap --variant=minbase bookworm + python3 python3-venv ca-certificates, apt caches,
#     docs, man pages and locales removed, then `podman import`. The Dockerfile's BASE build arg
#     points at it (python:3.11-slim elsewhere).
#  4. A wheelhouse of deploy/docker/requirements.txt built on the host with pip (cp311 manylinux,
#     the same Python as bookworm's python3 3.11), cached under $CACHE/wheels.
#  5. Stages a build context (Dockerfile, .dockerignore, service/, maps/, deploy/docker/ with the
#     wheels, models/default.onnx - the test fixture model when the default model does not exist
#     yet) and runs `podman build --format docker` (docker format keeps HEALTHCHECK).
#  6. Runs it read-only as its non-root user on 127.0.0.1:<free port>; times start -> /health/ready
#     200; checks the HEALTHCHECK command, POST /predict on the demo site (and 415/422/404 answers),
#     the uid, a mine's own maps mounted with -v on /app/maps; then `podman stop --time 30`
#     (SIGTERM): the container must exit 0, having logged its drain, within the grace period.
#  7. Prints the image size (podman image inspect) and cold-start-to-ready seconds; fails when the
#     image is over MMP_CT_MAX_IMAGE_MB (default 500).
set -euo pipefail
cd "$(dirname "$0")/.."
REPO=$(pwd)
PY=${PYTHON:-$REPO/.venv/bin/python}
[ -x "$PY" ] || PY=python3
CACHE=${MMP_CT_CACHE:-/var/cache/mmp-container}
BASE_IMG=${MMP_CT_BASE_IMAGE:-localhost/mmp-base:bookworm-py311}
IMG=${MMP_CT_IMAGE:-localhost/mine-motion-prediction:test}
MAX_MB=${MMP_CT_MAX_IMAGE_MB:-500}
MIRROR=${MMP_CT_DEBIAN_MIRROR:-http://deb.debian.org/debian}
T0=$(date +%s)

say() { printf '== container: %s\n' "$*"; }
skip() { printf 'SKIP container test: %s\n' "$*"; exit 0; }
fail() { printf 'FAIL container test: %s\n' "$*" >&2; exit 1; }

# ---------------------------------------------------------------- 1. tools
if ! command -v podman >/dev/null || ! command -v runc >/dev/null || ! command -v debootstrap >/dev/null; then
  [ "$(id -u)" = 0 ] || skip "podman/runc/debootstrap missing and not root to apt-get install them"
  say "installing podman runc debootstrap"
  if ! (export DEBIAN_FRONTEND=noninteractive
        timeout 300 apt-get install -y -q --no-install-recommends podman runc debootstrap >/tmp/mmp-ct-apt.log 2>&1 \
        || { timeout 120 apt-get update -q >>/tmp/mmp-ct-apt.log 2>&1 \
             && timeout 300 apt-get install -y -q --no-install-recommends podman runc debootstrap >>/tmp/mmp-ct-apt.log 2>&1; }); then
    tail -5 /tmp/mmp-ct-apt.log >&2 || true
    skip "apt-get install podman runc debootstrap failed (log /tmp/mmp-ct-apt.log)"
  fi
fi
[ "$(id -u)" = 0 ] || skip "needs root (rootful podman with runc; rootless podman is not set up here)"

# ---------------------------------------------------------------- 2. containers.conf
mkdir -p "$CACHE"
export CONTAINERS_CONF=$CACHE/containers.conf
cat >"$CONTAINERS_CONF" <<'EOF'
[containers]
default_ulimits = ["nofile=20000:20000", "nproc=4096:4096"]
[engine]
runtime = "runc"
events_logger = "file"
EOF
podman info >/dev/null 2>&1 || { podman info 2>&1 | tail -5 >&2; skip "podman cannot run on this machine (podman info failed)"; }

WORK=$(mktemp -d /tmp/mmp-ct.XXXXXX)
CIDS=()
# podman's own stderr (e.g. "unable to get systemd connection to add healthchecks" on a machine
# without systemd: harmless, the HEALTHCHECK is still run below with `podman healthcheck run`).
pm() { podman "$@" 2>>"$WORK/podman.log"; }
cleanup() {
  local c
  for c in "${CIDS[@]}"; do podman rm -f -t 0 "$c" >/dev/null 2>&1 || true; done
  rm -rf "$WORK"
  if [ "${MMP_CT_KEEP_IMAGE:-1}" = 0 ]; then podman rmi -f "$IMG" >/dev/null 2>&1 || true; fi
  podman image prune -f >/dev/null 2>&1 || true
}
trap cleanup EXIT

# ---------------------------------------------------------------- 3. the local base image
if podman image exists "$BASE_IMG"; then
  say "base image $BASE_IMG cached"
else
  say "building base image $BASE_IMG with debootstrap (bookworm minbase + python3)"
  ROOT=$WORK/rootfs
  timeout 600 debootstrap --variant=minbase bookworm "$ROOT" "$MIRROR" >"$WORK/debootstrap.log" 2>&1 \
    || { tail -5 "$WORK/debootstrap.log" >&2; fail "debootstrap failed"; }
  timeout 300 chroot "$ROOT" /bin/sh -c 'DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends python3 python3-venv ca-certificates' \
    >"$WORK/base-apt.log" 2>&1 || { tail -5 "$WORK/base-apt.log" >&2; fail "apt-get install python3 in the base failed"; }
  # Not needed to serve: apt caches and lists, docs, man pages, locales, iconv modules, the parts of
  # the standard library only tools use.
  (cd "$ROOT" && rm -rf var/cache/apt/*.bin var/cache/apt/archives/*.deb var/lib/apt/lists/* usr/share/doc/* \
     usr/share/man/* usr/share/info/* var/log/*.log var/log/apt/* usr/lib/x86_64-linux-gnu/gconv \
     usr/lib/python3.11/{lib2to3,pydoc_data,idlelib,test} \
   && find usr/share/locale -mindepth 1 -maxdepth 1 ! -name locale.alias -exec rm -rf {} +)
  tar -C "$ROOT" -c . | podman import --change 'CMD ["/bin/bash"]' - "$BASE_IMG" >/dev/null
  rm -rf "$ROOT"
fi
BASE_PY=$(podman run --rm "$BASE_IMG" python3 -c 'import sys; print("%d.%d" % sys.version_info[:2])')
HOST_PY=$("$PY" -c 'import sys; print("%d.%d" % sys.version_info[:2])')
[ "$BASE_PY" = "$HOST_PY" ] || fail "the base image has Python $BASE_PY, the host $HOST_PY: host-built wheels would not fit"

# ---------------------------------------------------------------- 4. wheelhouse (host pip, cached)
WHEELS=$CACHE/wheels
mkdir -p "$WHEELS"
REQ=deploy/docker/requirements.txt
if ! "$PY" -m pip download -q --no-deps --only-binary=:all: --no-index --find-links "$WHEELS" -r "$REQ" -d "$WHEELS" >/dev/null 2>&1; then
  say "downloading the serving wheels"
  "$PY" -m pip download -q --no-deps --only-binary=:all: -r "$REQ" -d "$WHEELS" 2>&1 | grep -v '^WARNING: Location' || true
  "$PY" -m pip download -q --no-deps --only-binary=:all: --no-index --find-links "$WHEELS" -r "$REQ" -d "$WHEELS" >/dev/null \
    || fail "wheelhouse incomplete for $REQ"
fi

# ---------------------------------------------------------------- 5. build
CTX=$WORK/context
mkdir -p "$CTX/models" "$CTX/deploy"
cp Dockerfile .dockerignore "$CTX/"
cp -r service maps "$CTX/"
cp -r deploy/docker "$CTX/deploy/docker"
find "$CTX" -name __pycache__ -prune -exec rm -rf {} +
rm -f "$CTX"/deploy/docker/wheels/*.whl
while read -r w; do cp -l "$WHEELS/$w" "$CTX/deploy/docker/wheels/" 2>/dev/null || cp "$WHEELS/$w" "$CTX/deploy/docker/wheels/"; done \
  < <("$PY" - "$REQ" "$WHEELS" <<'EOF'
import re, sys
from pathlib import Path
want = {}
for line in Path(sys.argv[1]).read_text().splitlines():
    line = line.split("#", 1)[0].strip()
    if line:
        name, ver = line.split("==")
        want[re.sub(r"[-_.]+", "_", name).lower()] = ver
for f in sorted(Path(sys.argv[2]).glob("*.whl")):
    name, ver = f.name.split("-")[:2]
    if want.get(re.sub(r"[-_.]+", "_", name).lower()) == ver:
        print(f.name)
EOF
)
MODEL_NOTE="models/default.onnx"
if [ -f models/default.onnx ]; then
  cp models/default.onnx "$CTX/models/default.onnx"
else
  MODEL_NOTE="the test fixture model (models/default.onnx does not exist yet)"
  "$PY" -c "import sys; sys.path.insert(0, 'tests'); from pathlib import Path; from service_helpers import write_fixture_model; write_fixture_model(Path(sys.argv[1]))" \
    "$CTX/models/default.onnx"
fi
chmod -R a+rX,go-w "$CTX"
say "building $IMG (base $BASE_IMG, model: $MODEL_NOTE)"
TB=$(date +%s)
timeout 600 podman build -q --format docker --layers --build-arg "BASE=$BASE_IMG" -t "$IMG" "$CTX" >"$WORK/build.log" 2>&1 \
  || { tail -30 "$WORK/build.log" >&2; fail "podman build failed"; }
say "built in $(( $(date +%s) - TB )) s"
SIZE=$(podman image inspect --format '{{.Size}}' "$IMG")
SIZE_MB=$(( SIZE / 1000000 ))

# ---------------------------------------------------------------- 6. run and check
free_port() { "$PY" -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }
wait_ready() {  # url cid timeout_s -> prints seconds to ready
  "$PY" - "$@" <<'EOF'
import subprocess, sys, time, urllib.request
url, cid, limit = sys.argv[1], sys.argv[2], float(sys.argv[3])
t0 = time.monotonic()
while time.monotonic() - t0 < limit:
    try:
        with urllib.request.urlopen(url + "/health/ready", timeout=1) as r:
            if r.status == 200:
                print(f"{time.monotonic() - t0:.2f}")
                sys.exit(0)
    except Exception:
        pass
    st = subprocess.run(["podman", "inspect", "-f", "{{.State.Running}}", cid], capture_output=True, text=True).stdout.strip()
    if st == "false":
        sys.exit("container exited before ready")
    time.sleep(0.1)
sys.exit(f"not ready within {limit} s")
EOF
}
PORT=$(free_port)
URL=http://127.0.0.1:$PORT
say "running on $URL (read-only root filesystem, non-root)"
TR=$("$PY" -c 'import time; print(time.monotonic())')
CID=$(pm run -d --read-only --tmpfs /tmp:rw,size=16m -p "127.0.0.1:$PORT:8000" -e MMP_DRAIN_DELAY_S=1 "$IMG")
CIDS+=("$CID")
READY_S=$(wait_ready "$URL" "$CID" 90) || { podman logs "$CID" 2>&1 | tail -20 >&2; fail "container not ready"; }
say "ready ${READY_S} s after podman run"

"$PY" - "$URL" <<'EOF' || { podman logs "$CID" 2>&1 | tail -20 >&2; fail "HTTP checks failed"; }
import json, math, sys, urllib.error, urllib.request
url = sys.argv[1]

def call(method, path, body=None, ctype="application/json"):
    req = urllib.request.Request(url + path, data=body, method=method, headers={"content-type": ctype} if body is not None else {})
    try:
        with urllib.request.urlopen(req, timeout=30) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()

def road(x):
    return 12.0 * math.sin(x / 90.0), math.atan2(12.0 / 90.0 * math.cos(x / 90.0), 1.0)

def agent(aid, x, v=8.0):
    y, h = road(x)
    return {"agent_id": aid, "vehicle_type": "dump_truck", "history": [
        {"t": 100.0 + 0.5 * i, "x": x - v * 0.5 * (5 - i) * math.cos(h), "y": y - v * 0.5 * (5 - i) * math.sin(h),
         "heading": h, "speed": v} for i in range(6)]}

s, b = call("GET", "/health/live"); assert s == 200, (s, b)
s, b = call("GET", "/v1/sites"); assert s == 200 and "demo-pit" in [x["id"] for x in json.loads(b)["sites"]], (s, b)
req = json.dumps({"site_id": "demo-pit", "agents": [agent("truck-1", -250.0), agent("truck-2", 0.0)]}).encode()
s, b = call("POST", "/predict", req); assert s == 200, (s, b[:500])
doc = json.loads(b)
assert [p["agent_id"] for p in doc["predictions"]] == ["truck-1", "truck-2"], doc
for p in doc["predictions"]:
    assert p["modes"] and abs(sum(m["probability"] for m in p["modes"]) - 1.0) < 1e-6, p
    assert all(math.isfinite(pt["x"]) and math.isfinite(pt["y"]) for m in p["modes"] for pt in m["trajectory"])
s, b = call("POST", "/predict", req, ctype="text/plain"); assert s == 415, (s, b)
s, b = call("POST", "/predict", b"\x00\xff{garbage"); assert s == 422 and json.loads(b)["detail"], (s, b)
s, b = call("POST", "/predict", json.dumps({"site_id": "../../etc/passwd", "agents": [agent("a", 0.0)]}).encode())
assert s == 404, (s, b)
s, b = call("GET", "/metrics"); assert s == 200 and b"mmp_" in b, s
print(f"predict ok: {len(doc['predictions'])} agents, {len(doc['predictions'][0]['modes'])} modes, model {doc['model']['name']}")
EOF
pm healthcheck run "$CID" >/dev/null || fail "the image's HEALTHCHECK command failed on a ready container"
UID_IN=$(pm exec "$CID" id -u); [ "$UID_IN" != 0 ] || fail "the service runs as root"
pm exec "$CID" sh -c 'touch /app/x 2>/dev/null' && fail "the root filesystem is writable" || true
say "healthcheck ok, uid $UID_IN, root filesystem read-only"

# a mine's own maps on /app/maps (another site id)
MAPS2=$WORK/mine-maps
mkdir -p "$MAPS2"
"$PY" - maps/demo-pit.geojson "$MAPS2/north-pit.geojson" <<'EOF'
import json, sys
doc = json.load(open(sys.argv[1]))
doc["site"]["id"] = "north-pit"
doc["site"]["name"] = "North pit (container test)"
json.dump(doc, open(sys.argv[2], "w"))
EOF
chmod -R a+rX "$MAPS2"
PORT2=$(free_port)
CID2=$(pm run -d --read-only -p "127.0.0.1:$PORT2:8000" -v "$MAPS2:/app/maps:ro" "$IMG")
CIDS+=("$CID2")
wait_ready "http://127.0.0.1:$PORT2" "$CID2" 90 >/dev/null || { podman logs "$CID2" 2>&1 | tail -20 >&2; fail "container with mounted maps not ready"; }
"$PY" -c "import json, sys, urllib.request; ids = [s['id'] for s in json.load(urllib.request.urlopen(sys.argv[1] + '/v1/sites'))['sites']]; assert ids == ['north-pit'], ids" \
  "http://127.0.0.1:$PORT2" || fail "mounted maps not served"
pm rm -f -t 0 "$CID2" >/dev/null
say "-v /path/maps:/app/maps serves the mounted site"

# graceful stop: SIGTERM -> drain -> exit 0 within the grace period
TS=$("$PY" -c 'import time; print(time.monotonic())')
pm stop --time 30 "$CID" >/dev/null
STOP_S=$("$PY" -c "import time; print(f'{time.monotonic() - $TS:.2f}')")
CODE=$(podman inspect -f '{{.State.ExitCode}}' "$CID")
[ "$CODE" = 0 ] || { podman logs "$CID" 2>&1 | tail -20 >&2; fail "exit code $CODE after SIGTERM (want 0)"; }
podman logs "$CID" >"$WORK/service.log" 2>&1 || true
grep -q '"draining"' "$WORK/service.log" || { tail -20 "$WORK/service.log" >&2; fail "no drain logged after SIGTERM"; }
"$PY" -c "import sys; sys.exit(0 if float(sys.argv[1]) < 30 else 1)" "$STOP_S" || fail "stop took $STOP_S s (SIGKILL at 30 s)"
say "SIGTERM: drained and exited 0 in ${STOP_S} s"

# ---------------------------------------------------------------- 7. report
say "image $IMG: ${SIZE_MB} MB (podman image inspect .Size), base $BASE_IMG"
say "cold start to ready: ${READY_S} s; graceful stop: ${STOP_S} s; total $(( $(date +%s) - T0 )) s"
[ "$SIZE_MB" -le "$MAX_MB" ] || fail "image ${SIZE_MB} MB is over ${MAX_MB} MB"
echo "PASS container test"
