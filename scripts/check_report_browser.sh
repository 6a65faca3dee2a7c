#!/usr/bin/env bash
# Open an inloc HTML report in headless Chromium (Debian: apt-get install chromium) and check that it renders:
# a screenshot is written and every <img> of the DOM points to a file that exists.
# Usage: scripts/check_report_browser.sh REPORT_DIR [SCREENSHOT.png]
set -euo pipefail
dir=$(cd "$1" && pwd); shot=${2:-$dir/screenshot.png}
flags=(--headless --no-sandbox --disable-gpu --disable-quic --no-first-run --disable-background-networking
       --disable-component-update --disable-sync --user-data-dir="$(mktemp -d)")
chromium "${flags[@]}" --window-size=1500,1800 --screenshot="$shot" "file://$dir/index.html" 2>/dev/null
test -s "$shot"
dom=$(chromium "${flags[@]}" --dump-dom "file://$dir/index.html" 2>/dev/null)
n=0
for src in $(grep -o 'src="[^"]*"' <<<"$dom" | cut -d'"' -f2); do
  test -s "$dir/$src" || { echo "missing image: $src"; exit 1; }
  n=$((n + 1))
done
echo "rendered: $shot ($n images, all present)"
