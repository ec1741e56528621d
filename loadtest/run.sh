#!/usr/bin/env bash
# Load test round: scrape /metrics, run Locust headless, scrape /metrics again, summarize.
#   loadtest/run.sh URL USERS DURATION OUTDIR
#   loadtest/run.sh http://127.0.0.1:8000 20 2m loadtest/results/u20
# Writes OUTDIR/{metrics_before.txt,metrics_after.txt,run.json,locust.log,locust_*.csv,summary.json}
# and prints a markdown table. Exit status: Locust's (non-zero when a request failed) or summarize's.
# Env: LOCUST, PYTHON (default: the repo's .venv), PLANNER_API_KEY, LOCUST_* knobs (see locustfile.py).
set -euo pipefail

if [[ $# -ne 4 ]]; then
    echo "usage: $0 URL USERS DURATION OUTDIR   (e.g. $0 http://127.0.0.1:8000 20 2m out/u20)" >&2
    exit 2
fi
URL="${1%/}" USERS="$2" DURATION="$3" OUTDIR="$4"

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
ROOT="$(cd "$HERE/.." && pwd)"
PYTHON="${PYTHON:-$ROOT/.venv/bin/python}"
LOCUST="${LOCUST:-$ROOT/.venv/bin/locust}"

[[ "$URL" =~ ^https?://(127\.0\.0\.1|localhost|\[::1\])(:[0-9]+)?$ ]] || { echo "run.sh: URL must be loopback, got $URL" >&2; exit 2; }
[[ "$USERS" =~ ^[0-9]+$ && "$USERS" -ge 1 && "$USERS" -le 1000 ]] || { echo "run.sh: USERS must be 1..1000" >&2; exit 2; }
[[ "$DURATION" =~ ^[0-9]+[smh]?$ ]] || { echo "run.sh: DURATION like 90s, 2m, 1h" >&2; exit 2; }
[[ -x "$LOCUST" ]] || { echo "run.sh: locust not found at $LOCUST (make venv; pip install '.[load]')" >&2; exit 2; }
mkdir -p "$OUTDIR"

scrape() {  # scrape URL/metrics into file $1
    "$PYTHON" - "$URL/metrics" "$1" <<'PY'
import os, sys, urllib.request
req = urllib.request.Request(sys.argv[1])
key = os.environ.get("PLANNER_API_KEY")
if key:
    req.add_header("X-API-Key", key)
try:
    with urllib.request.urlopen(req, timeout=15) as r:
        data = r.read()
except Exception as e:  # noqa: BLE001
    sys.exit(f"run.sh: cannot scrape {sys.argv[1]}: {e}")
open(sys.argv[2], "wb").write(data)
PY
}

scrape "$OUTDIR/metrics_before.txt"
t_start="$(date +%s.%N)"
set +e
"$LOCUST" -f "$HERE/locustfile.py" --headless -H "$URL" -u "$USERS" -r "$USERS" --run-time "$DURATION" \
    --csv "$OUTDIR/locust" --only-summary 2>&1 | tee "$OUTDIR/locust.log"
locust_rc=${PIPESTATUS[0]}
set -e
t_end="$(date +%s.%N)"
scrape "$OUTDIR/metrics_after.txt"

cat >"$OUTDIR/run.json" <<JSON
{"url": "$URL", "users": $USERS, "duration": "$DURATION", "t_start": $t_start, "t_end": $t_end, "locust_rc": $locust_rc}
JSON

"$PYTHON" "$HERE/summarize.py" "$OUTDIR"
exit "$locust_rc"
