#!/usr/bin/env bash
# ManiSkill evaluation smoke test: one short PullCubeTool-v1 episode (capped at 12 steps) run by
# integrations/maniskill/evaluate against a real samtm-service on the default checkpoint
# (assets/checkpoint if present, else a freshly initialised samtm-small one), then a rerun that
# must resume (skip the finished episode). A few minutes on 2 cores.
set -euo pipefail
cd "$(dirname "$0")/../.."
py="$(integrations/maniskill/setup | tail -n 1)"
export SAMTM_PYTHON="$py"
target="${CARGO_TARGET_DIR:-$PWD/target}"
svc="${SAMTM_SERVICE_BIN:-$target/debug/samtm-service}"
[ -n "${SAMTM_SERVICE_BIN:-}" ] || cargo build -q -p samtm-service --bin samtm-service
work="$(mktemp -d)"
export SAMTM_DOMAIN="eval$$"
pid=""
cleanup() { [ -n "$pid" ] && kill "$pid" 2>/dev/null && wait "$pid" 2>/dev/null; rm -rf "$work"; }
trap cleanup EXIT

ckpt=assets/checkpoint
if [ ! -f "$ckpt/config.json" ]; then
  ckpt="$work/checkpoint"
  "$svc" init-checkpoint --preset samtm-small --variant samtm --out "$ckpt" >/dev/null
  echo "checkpoint: freshly initialised samtm-small (untrained: success is not expected)"
fi
"$svc" serve --checkpoint "$ckpt" --name eval-smoke > "$work/service.log" 2>&1 &
pid=$!

echo "-- evaluate 1 episode (12 steps)"
integrations/maniskill/evaluate --task PullCubeTool-v1 --episodes 1 --max-steps 12 \
  --service eval-smoke --out "$work/out" --reconnect-timeout 120 --strip-every 3 2>&1 \
  | grep -v WARNING | tail -n 4
"$py" - "$work/out" <<'PY'
import json, sys, os
out = sys.argv[1]
ep = json.load(open(os.path.join(out, "episodes", "seed100000.json")))
s = json.load(open(os.path.join(out, "summary.json")))
assert ep["error"] is None, ep["error"]
assert ep["steps"] == 12 or ep["success"], ep
assert ep["client_latency_us"]["n"] == ep["steps"], ep["client_latency_us"]
assert s["episodes"] == 1 and len(s["wilson95"]) == 2
assert os.path.getsize(os.path.join(out, "rollout_seed100000.png")) > 1000
print(f"episode ok: {ep['steps']} steps, {ep['sim_steps_per_s']} sim steps/s, "
      f"client latency p50 {ep['client_latency_us']['p50']} us")
PY
echo "-- evaluate --checkpoint starts and stops its own service"
own="$work/own"
SAMTM_SERVICE_BIN="$svc" integrations/maniskill/evaluate --checkpoint "$ckpt" --episodes 1 \
  --seed-start 300000 --max-steps 4 --out "$own" --no-strip --trace-tracks > "$work/own.log" 2>&1 \
  || { cat "$work/own.log"; echo "evaluate --checkpoint failed"; exit 1; }
"$py" - "$own" <<'PY'
import json, sys, os
ep = json.load(open(os.path.join(sys.argv[1], "episodes", "seed300000.json")))
assert ep["error"] is None and ep["steps"] >= 1, ep
moved = ep["trace"]["track_displacement"]  # --trace-tracks: (views, points, 2) per step
assert len(moved) == ep["steps"] and moved[0] is not None, moved
assert len(moved[0]) == 2 and len(moved[0][0]) == 32 and len(moved[0][0][0]) == 2, moved[0]
print(f"own service: {ep['steps']} steps, no separately started service, tracks traced")
PY
grep -q "starting .*samtm-service serve" "$work/own.log" || { cat "$work/own.log"; exit 1; }
echo "-- rerun resumes"
# To a file, then grep: `evaluate | grep -q` can kill evaluate with SIGPIPE (pipefail fails it).
integrations/maniskill/evaluate --episodes 1 --max-steps 12 --service eval-smoke --out "$work/out" \
  > "$work/rerun.log" 2>&1 || { cat "$work/rerun.log"; echo "rerun failed"; exit 1; }
grep -q "1 of 1 episodes already" "$work/rerun.log" || { cat "$work/rerun.log"; echo "rerun did not resume"; exit 1; }
echo "-- a service restart fails that episode and the evaluation goes on"
log="$work/restart.log"
integrations/maniskill/evaluate --episodes 2 --seed-start 200000 --max-steps 12 --log-every 1 \
  --service eval-smoke --out "$work/restart" --reconnect-timeout 120 --no-strip > "$log" 2>&1 &
eval_pid=$!
for _ in $(seq 1 600); do grep -q "seed 200000 step 3" "$log" && break; sleep 0.2; done
grep -q "seed 200000 step 3" "$log" || { cat "$log"; echo "evaluation did not start"; exit 1; }
kill -9 "$pid"; wait "$pid" 2>/dev/null || true
"$svc" serve --checkpoint "$ckpt" --name eval-smoke > "$work/service2.log" 2>&1 &
pid=$!
wait "$eval_pid" || { cat "$log"; echo "evaluate failed after the restart"; exit 1; }
"$py" - "$work/restart" <<'PY'
import json, sys, os
d = os.path.join(sys.argv[1], "episodes")
a = json.load(open(os.path.join(d, "seed200000.json")))
b = json.load(open(os.path.join(d, "seed200001.json")))
assert not a["success"] and a["error_kind"] in ("ServiceGone", "Timeout", "UnknownSession"), a
assert b["error"] is None and b["steps"] >= 1, b
print(f"restart: seed 200000 failed with {a['error_kind']} at step {a['steps']}, seed 200001 ran {b['steps']} steps")
PY
echo "evaluation smoke test passed"
