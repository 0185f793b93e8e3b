# Sourced by the figure scripts: starts the grasp service with $CHECKPOINT on a free local port,
# logging to $OUT/service.log, sets URL, and stops it when the script exits. Needs PY, CHECKPOINT, OUT.
PORT=$("$PY" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
URL="http://127.0.0.1:$PORT"
echo "starting the grasp service on $URL with $CHECKPOINT (log: $OUT/service.log)"
GDN_HOST=127.0.0.1 GDN_PORT=$PORT GDN_TORCH_THREADS=1 GDN_LOG_LEVEL=warning GDN_CHECKPOINT=$CHECKPOINT \
  "$PY" -m service >"$OUT/service.log" 2>&1 &
SERVICE_PID=$!
trap 'kill -TERM "$SERVICE_PID" 2>/dev/null && wait "$SERVICE_PID" || true' EXIT
