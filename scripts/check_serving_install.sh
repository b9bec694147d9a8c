#!/usr/bin/env bash
# The Dockerfile's install steps in a plain virtual environment (no Docker engine here):
# install without the train extra, check torch is absent, serve the bundled model on
# 127.0.0.1 and send one real request.
#   scripts/check_serving_install.sh [MODEL] [DATAROOT]
set -euo pipefail
cd "$(dirname "$0")/.."
MODEL=${1:-models/superfusion-long.onnx}
DATA=${2:-}
VENV=$(mktemp -d /tmp/sf-serve-venv.XXXX)
PORT=${PORT:-8765}
python3 -m venv "$VENV"
# the Dockerfile's install: exact versions from the lock file
"$VENV/bin/pip" install -q -c constraints.txt pip
"$VENV/bin/pip" install -q -c constraints.txt --build-constraint constraints.txt ".[serve,openvino,fast]"
"$VENV/bin/python" -c "from superfusion.runtime import kernels; from superfusion.runtime.engine import warm_kernels; assert kernels.available(); warm_kernels()"
"$VENV/bin/pip" check
if "$VENV/bin/python" -c "import torch" 2>/dev/null; then echo "FAIL: torch is installed"; exit 1; fi
echo "serving install: ok, no torch ($(du -sh "$VENV" | cut -f1))"
if [ -z "$DATA" ]; then
  DATA=$(mktemp -d /tmp/sf-serve-data.XXXX)
  "$VENV/bin/superfusion" simulate --dataroot "$DATA" --scenes 1 --samples 2 --seed 7 --quiet >/dev/null
fi
"$VENV/bin/superfusion" serve --model "$MODEL" --port "$PORT" --threads 2 --log-level warning &
PID=$!
trap 'kill $PID 2>/dev/null || true' EXIT
for _ in $(seq 120); do curl -sf "http://127.0.0.1:$PORT/readyz" >/dev/null && break; sleep 0.5; done
"$VENV/bin/python" - "$DATA" "$PORT" <<'PY'
import json, subprocess, sys
from superfusion.datasets.nuscenes import NuScenesReader
data, port = sys.argv[1], sys.argv[2]
r = NuScenesReader(data)
tok = r.sample_tokens()[-1]
cam, lidar = r.key_sample_data(tok, "CAM_FRONT"), r.key_sample_data(tok, "LIDAR_TOP")
c = r.calibration(tok)
calib = {**c.to_dict(), "ego_pose": r.ego_pose(lidar).tolist(), "token": tok}
open("/tmp/sf-calib.json", "w").write(json.dumps(calib))
out = subprocess.run(["curl", "-s", "-F", f"image=@{r.path(cam)}", "-F", f"points=@{r.path(lidar)}",
                      "-F", "calibration=</tmp/sf-calib.json", f"http://127.0.0.1:{port}/v1/map"],
                     capture_output=True, text=True, check=True).stdout
body = json.loads(out)
print("POST /v1/map ->", len(body["elements"]), "elements; timings_ms", body["timings_ms"])
model = json.loads(subprocess.run(["curl", "-s", f"http://127.0.0.1:{port}/v1/model"], capture_output=True, text=True,
                                  check=True).stdout)
print("backend:", model["backend"])
PY
rm -rf "$VENV"
