#!/bin/sh
# Chromium full screen on the touchscreen, showing the RetroScope UI once the server answers.
URL="${RETROSCOPE_URL:-http://127.0.0.1:8000/}"
for _ in $(seq 1 120); do
  curl -fsS -o /dev/null "${URL}api/v1/status" && break
  sleep 1
done
BROWSER=$(command -v chromium-browser || command -v chromium)
exec "$BROWSER" --kiosk --noerrdialogs --disable-infobars --no-first-run --disable-session-crashed-bubble \
  --disable-features=Translate --overscroll-history-navigation=0 --password-store=basic \
  --check-for-update-interval=31536000 "$URL"
