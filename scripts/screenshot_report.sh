#!/usr/bin/env bash
# Screenshots a report page in headless Chromium (Debian: `apt-get install chromium`), to check
# that a real browser shows it: scripts/screenshot_report.sh out/demo/report.html shot.png [width height]
set -euo pipefail
page=$(realpath "$1")
shot=${2:-report.png}
width=${3:-1400}
height=${4:-3200}
browser=$(command -v chromium || command -v chromium-browser || command -v google-chrome || true)
if [ -z "$browser" ]; then
  echo "no Chromium found (install the chromium package)" >&2
  exit 1
fi
"$browser" --headless --no-sandbox --disable-gpu --hide-scrollbars \
  --window-size="$width,$height" --screenshot="$shot" "file://$page" 2>/dev/null
echo "wrote $shot"
