#!/usr/bin/env bash
# Rebuilds service/default_model/: the checkpoint an empty store is seeded with.
# simple_cnn_lite at 64 px (small enough to commit, fast enough for a 5 x 60 Hz hand on 2 cores: the Bristol
# simple_cnn at 64 px topped out near 270 frames/s served here, below the rig's 300), trained by the
# project's own tactile-train on the simulated five-fingertip hand (tactile-sim, seed 0): the sensors it
# registers, sim_tip_0 .. sim_tip_4, are exactly those fingertips, so tactile-rig's ground truth matches.
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=${DATA:-$(mktemp -d)/sim_hand}
PER_SENSOR=${PER_SENSOR:-1000}
EPOCHS=${EPOCHS:-40}
LIMIT=${LIMIT:-$PER_SENSOR}
OUT=service/default_model
ARCH=${ARCH:-simple_cnn_lite}

[ -d "$DATA/sim_tip_4" ] || tactile-sim generate --sensors 5 --per-sensor "$PER_SENSOR" --seed 0 --out "$DATA"
rm -rf "$OUT.new"
tactile-train --arch "$ARCH" --size 64 --data "$DATA"/sim_tip_{0,1,2,3,4} \
  --epochs "$EPOCHS" --patience 5 --batch-size 64 --lr 1e-3 --max-shift 2 --seed 0 --limit "$LIMIT" --out "$OUT.new"
# Only what the service needs: the two checkpoint files (no resume state) and the default sensors.
mkdir -p "$OUT.new/keep"
mv "$OUT.new/model.safetensors" "$OUT.new/manifest.json" "$OUT.new/keep/"
python - "$OUT.new/keep" <<'PY'
import json, sys
out = sys.argv[1]
sensors = [{"id": f"sim_tip_{k}", "model": "default:production",
            "notes": f"simulated fingertip {k} of the five-fingertip hand (tactile-sim --seed 0)"} for k in range(5)]
json.dump(sensors, open(f"{out}/sensors.json", "w"), indent=2)
PY
rm -rf "$OUT" && mv "$OUT.new/keep" "$OUT" && rm -rf "$OUT.new"
ls -la "$OUT"
