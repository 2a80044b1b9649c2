#!/usr/bin/env bash
# The README's dashboard screenshot from a real demo: runs `tikf demo --http` (synthetic trial, 7 ms delay,
# 5 ms jitter, 20 % loss: the demo's defaults), waits until the trial is AT_S seconds in, screenshots the page with
# Debian's headless chromium, checks /metrics with promtool where it is installed, and stops the demo.
#   deploy/dashboard-screenshot.sh [OUT.png]      (default docs/figures/dashboard.png; PORT, AT_S, TIKF)
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-docs/figures/dashboard.png}
PORT=${PORT:-8057}
AT_S=${AT_S:-25}
TIKF=${TIKF:-.venv/bin/tikf}
PY=${PY:-.venv/bin/python}
tmp=$(mktemp -d)
"$TIKF" demo --duration-s $((AT_S + 20)) --http "127.0.0.1:$PORT" --out "$tmp/demo" >"$tmp/demo.log" 2>&1 &
demo=$!
trap 'kill -INT $demo 2>/dev/null || true; wait $demo 2>/dev/null || true; rm -rf "$tmp"' EXIT
# until the monitor has seen AT_S s of the trial (at most 3 minutes, the estimator compiles on a first run)
for _ in $(seq 360); do
  if "$PY" - "$PORT" "$AT_S" <<'PYEOF' 2>/dev/null; then break; fi
import json, sys, urllib.request
d = json.load(urllib.request.urlopen(f"http://127.0.0.1:{sys.argv[1]}/api/live", timeout=2))
t = d["series"]["t_s"]
sys.exit(0 if t and t[-1] is not None and t[-1] >= float(sys.argv[2]) else 1)
PYEOF
  kill -0 $demo 2>/dev/null || { echo "the demo ended early:"; tail -20 "$tmp/demo.log"; exit 1; }
  sleep 0.5
done
chromium --headless --no-sandbox --disable-gpu --no-first-run --disable-background-networking \
  --disable-component-update --disable-sync --user-data-dir="$tmp/profile" --virtual-time-budget=2500 \
  --hide-scrollbars --window-size=1400,1500 --screenshot="$OUT" "http://127.0.0.1:$PORT/" 2>/dev/null
echo "screenshot: $OUT"
if command -v promtool >/dev/null; then
  "$PY" -c "import sys, urllib.request; sys.stdout.write(urllib.request.urlopen('http://127.0.0.1:$PORT/metrics').read().decode())" \
    >"$tmp/metrics.txt"
  promtool check metrics <"$tmp/metrics.txt" && echo "promtool check metrics: passed ($(grep -c '^# TYPE' "$tmp/metrics.txt") families)"
fi
