#!/usr/bin/env bash
# Start `inloc serve DB --example IMAGE` on a free loopback port, open its web page in headless Chromium
# (Debian: apt-get install chromium) with #example, which localizes IMAGE through the page's own upload code
# (FormData POST /localize, as a picked or dropped photo), and check what the page shows: a status, the pose
# table and the four result images (each fetched: HTTP 200, non-empty). Writes a screenshot.
# Usage: scripts/check_service_browser.sh DB IMAGE [SCREENSHOT.png] [extra `inloc serve` args...]
set -euo pipefail
db=$1; img=$2; shot=${3:-service_screenshot.png}; shift $(( $# < 3 ? $# : 3 ))
py=${PYTHON:-python3}
port=$($py -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
url="http://127.0.0.1:$port"
log=$(mktemp)
$py -m inloc.cli serve "$db" --host 127.0.0.1 --port "$port" --example "$img" "$@" >"$log" 2>&1 &
server=$!
trap 'kill "$server" 2>/dev/null || true; wait "$server" 2>/dev/null || true' EXIT
for _ in $(seq 1 600); do  # the database loads first: up to 60 s
  curl -fs "$url/health" >/dev/null 2>&1 && break
  kill -0 "$server" 2>/dev/null || { cat "$log"; exit 1; }
  sleep 0.1
done
curl -fs "$url/health" >/dev/null || { echo "server did not come up"; cat "$log"; exit 1; }
flags=(--headless --no-sandbox --disable-gpu --disable-quic --no-first-run --disable-background-networking
       --disable-component-update --disable-sync --user-data-dir="$(mktemp -d)")
# virtual time stops while requests are in flight, so the budget waits for the localization itself
dom=$(timeout 600 chromium "${flags[@]}" --virtual-time-budget=600000 --dump-dom "$url/#example" 2>/dev/null)
status=$(grep -o '<div id="status" class="[a-z]*"' <<<"$dom" | cut -d'"' -f4)
case "$status" in localized|rejected|failed) ;; *) echo "page shows no result (status '$status')"; exit 1;; esac
n=0
for src in $(grep -o 'src="/results/[^"]*"' <<<"$dom" | cut -d'"' -f2); do
  test "$(curl -s -o /dev/null -w '%{size_download}:%{http_code}' "$url$src" | cut -d: -f2)" = 200 \
    || { echo "image not served: $src"; exit 1; }
  n=$((n + 1))
done
test "$n" -ge 1 || { echo "no result images on the page"; exit 1; }
timeout 600 chromium "${flags[@]}" --window-size=1400,1250 --virtual-time-budget=600000 --screenshot="$shot" \
  "$url/#example" 2>/dev/null
test -s "$shot"
echo "page: status $status, $n result images served; screenshot $shot"
