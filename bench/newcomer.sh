#!/usr/bin/env bash
# The first hour of a new user, replayed: from a fresh clone, the README's quick start, the
# README's service quick start (token, serve, submit, status, Python client) and one Ctrl-C and
# resume, each step's output checked. Prints one line per step and the time it took; exits
# non-zero at the first step that does not do what the README says.
#
#   bench/newcomer.sh [REPO]        # REPO: the repository to clone (default: this one)
#
# It works in a new folder under $TMPDIR (kept, and printed, for a look afterwards), in a
# virtualenv that sees the system's site-packages (so `pip install -e .` installs pointmill
# only), with the numba cache of the fresh clone: the kernels are compiled once, as for a user.
set -euo pipefail

repo="$(cd "${1:-$(dirname "$0")/..}" && pwd)"
work="$(mktemp -d "${TMPDIR:-/tmp}/pointmill-newcomer-XXXXXX")"
port="${POINTMILL_NEWCOMER_PORT:-8000}"
unset NUMBA_CACHE_DIR POINTMILL_CONFIG POINTMILL_TOKEN POINTMILL_URL 2>/dev/null || true
log="$work/log"
mkdir -p "$log"
t_start=$SECONDS
step_t=$SECONDS

step() { printf '%-62s ' "$1"; step_t=$SECONDS; }
ok() { echo "ok ($((SECONDS - step_t)) s)${1:+ $1}"; }
fail() { echo "FAILED: $1"; echo "  logs in $log"; exit 1; }
expect() {  # expect FILE PATTERN...: every pattern (extended regex) found in FILE
  local f="$1"; shift
  for pat in "$@"; do grep -Eq -- "$pat" "$f" || fail "'$pat' not in $(basename "$f"): $(tail -3 "$f" | tr '\n' ' ')"; done
}
absent() {  # absent FILE PATTERN...: none of the patterns in FILE
  local f="$1"; shift
  for pat in "$@"; do ! grep -Eq -- "$pat" "$f" || fail "'$pat' in $(basename "$f")"; done
}
readme_block() {  # the bash block after <!-- $1 --> in the clone's README.md
  awk -v m="<!-- $1 -->" '$0 == m {f = 1; next} f && /^```bash/ {b = 1; next} b && /^```/ {exit} b {print}' README.md
}

echo "pointmill newcomer run in $work (clone of $repo)"

step "git clone"
git clone -q "$repo" "$work/pointmill" >"$log/clone.out" 2>&1 || fail "git clone"
cd "$work/pointmill"
ok

step "virtualenv (system site-packages)"
python3 -m venv --system-site-packages "$work/venv" >"$log/venv.out" 2>&1 || fail "venv"
# shellcheck disable=SC1091
source "$work/venv/bin/activate"
ok

step "quick start: $(readme_block 'quick start' | head -1)"
readme_block "quick start" >"$log/quickstart.sh"
grep -q "pointmill demo --out demo" "$log/quickstart.sh" || fail "the README's quick start changed"
bash -euo pipefail "$log/quickstart.sh" >"$log/quickstart.out" 2>"$log/quickstart.err" || fail "quick start (exit $?)"
cat "$log/quickstart.out" "$log/quickstart.err" >"$log/quickstart.all"
expect "$log/quickstart.all" "compiling kernels \(first run only\)"
expect "$log/quickstart.err" "mosaic CRS EPSG:25832" "^grid: 2 × 2 tiles" "^chunks [0-9]+/4 .*running: "
expect "$log/quickstart.out" "^state: succeeded; 4/4 chunks: 4 computed, 0 failed; [0-9,]+ points in [0-9.]+ s \([0-9.]+ M points/s\)" \
  "^DTM error vs true terrain: RMSE 0\.0[0-9]+ m over open ground" "^job file: .*demo/city.toml"
absent "$log/quickstart.err" "Traceback" "0\.00 M points/s"
[ -d demo/city.zarr ] && [ -f demo/city.toml ] && [ -f demo/city_quicklook.png ] || fail "demo/ is incomplete"
ok "$(grep -Eo 'RMSE [0-9.]+ m over open ground' "$log/quickstart.out")"

step "service quick start (token, serve, submit, status, client)"
readme_block "service quick start" >"$log/service.sh"
serve_line="$(grep -E '^pointmill serve .*# in a second terminal' "$log/service.sh")" || fail "no serve line in the README"
serve_cmd="${serve_line%%#*}"
# the second terminal: in the background here, until /health answers
awk -v s="$serve_line" -v c="$serve_cmd" -v port="$port" '
  $0 == s {print c " > \"$LOG/serve.out\" 2> \"$LOG/serve.err\" &";
           print "for i in $(seq 300); do curl -sf http://127.0.0.1:" port "/health >/dev/null && break; sleep 0.2; done"; next}
  {print}' "$log/service.sh" >"$log/service.run.sh"
export POINTMILL_PORT="$port" POINTMILL_URL="http://127.0.0.1:$port" LOG="$log"
(trap 'kill $(jobs -p) 2>/dev/null || true' EXIT; source "$log/service.run.sh") \
  >"$log/service.out" 2>"$log/service.err" || fail "service quick start (exit $?)"
expect "$log/service.out" "^[0-9]{8}-[0-9]{6}-[0-9a-f]+: succeeded; 4/4 chunks$" "^mosaic: .*demo/city.zarr$" \
  "^ID +STATE +CHUNKS +CREATED +OUTPUT$" "succeeded +4/4" "chunks: done 4" "^succeeded 4 chunks already done$"
expect "$log/service.err" "stored hashed in tokens.json"
expect "$log/serve.err" "serving http://127.0.0.1:$port"
absent "$log/service.err" "Traceback"
grep -Eq '^pm_[A-Za-z0-9_-]{40,}$' alice.token || fail "alice.token holds no token"
[ -z "$(git status --porcelain -- deploy)" ] || fail "something was written into deploy/"
ok

step "Ctrl-C halfway, then the same command resumes"
unset POINTMILL_PORT POINTMILL_URL
setsid pointmill run demo/city.toml --restart >"$log/ctrlc.out" 2>"$log/ctrlc.err" &
pid=$!
for _ in $(seq 1200); do
  grep -Eq "^chunks [1-9][0-9]*/4" "$log/ctrlc.err" && break
  kill -0 "$pid" 2>/dev/null || break
  sleep 0.1
done
kill -INT -- "-$pid" 2>/dev/null || true  # the whole process group, as a terminal's Ctrl-C
rc=0; wait "$pid" || rc=$?
[ "$rc" = 130 ] || fail "Ctrl-C: exit code $rc, not 130"
expect "$log/ctrlc.err" "^pointmill: interrupted: [1-3] of 4 chunks done and kept in .*demo/city.zarr; run the same command again to resume$"
absent "$log/ctrlc.err" "Traceback" "CancelledError" "distributed\." "KeyboardInterrupt"
done_before="$(sed -nE 's/^pointmill: interrupted: ([0-9]+) of 4.*/\1/p' "$log/ctrlc.err")"
pointmill run demo/city.toml >"$log/resume.out" 2>"$log/resume.err" || fail "resume (exit $?)"
expect "$log/resume.err" "^resuming .*demo/city.zarr"
expect "$log/resume.out" "^state: succeeded; 4/4 chunks: $((4 - done_before)) computed, $done_before already done \(skipped\), 0 failed"
ok "($done_before of 4 kept)"

echo "newcomer run passed in $((SECONDS - t_start)) s; everything is in $work"
