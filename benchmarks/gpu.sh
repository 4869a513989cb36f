#!/usr/bin/env bash
# One prepared GPU run, at most 10 minutes on one GPU (GPU time is short: run it once):
#   1. data: the quality benchmark's dataset (collect + shard on every core);
#   2. the paper preset trained with the real loader, without and with --amp: pairs/s and
#      rays/s (median step after warm-up), peak GPU memory, and the share of step time spent
#      waiting for data (the loader must keep up: batches pinned, copied non-blocking);
#   3. the quality benchmark (benchmarks/quality.py) with the paper preset for the minutes left.
# Prints two JSON lines (throughput, quality); everything else goes to $OUT.
#
#   bash benchmarks/gpu.sh            OUT=/tmp/nrc-gpu QUALITY_MINUTES=4 STEPS=150 by default
#   DEVICE=cpu STEPS=30 QUALITY_MINUTES=0.2 PRESET=tiny SCENES=5 bash benchmarks/gpu.sh   # a dry run here
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
BIN=$(dirname "$PY")  # the environment's nrc-model
OUT=${OUT:-/tmp/nrc-gpu}
STEPS=${STEPS:-150}
QUALITY_MINUTES=${QUALITY_MINUTES:-4}
WORKERS=${WORKERS:-$(( $(nproc) > 9 ? 8 : $(nproc) - 1 ))}
DEVICE=${DEVICE:-cuda}
PRESET=${PRESET:-paper}
SCENES=${SCENES:-60}
mkdir -p "$OUT"
if [ "$DEVICE" = cuda ]; then
  $PY -c "import torch; assert torch.cuda.is_available(), 'no CUDA device'; print(torch.cuda.get_device_name(0))" >&2
fi

$PY benchmarks/quality.py --data-only --out "$OUT" --scenes "$SCENES" >&2
PAIRS="$OUT/data/pairs"

for amp in off on; do
  run="$OUT/train-amp-$amp"
  rm -rf "$run"
  flag=""; [ "$amp" = on ] && flag="--amp"
  "$BIN/nrc-model" train --shards "$PAIRS" --out "$run" --preset "$PRESET" --device "$DEVICE" $flag --steps "$STEPS" \
      --workers "$WORKERS" --checkpoint-every 100000 --no-progress >&2
done

$PY - "$OUT" "$STEPS" "$PRESET" "$DEVICE" <<'EOF'
import json, statistics, sys
from pathlib import Path
out, steps = Path(sys.argv[1]), int(sys.argv[2])
result = {"benchmark": "gpu_throughput", "preset": sys.argv[3], "device": sys.argv[4], "steps": steps}
for amp in ("off", "on"):
    rows = [json.loads(line) for line in (out / f"train-amp-{amp}" / "metrics.jsonl").read_text().splitlines()]
    rows = rows[min(20, len(rows) // 4):]  # after warm-up (cuDNN autotuning, the loader's start)
    cfg = json.loads((out / f"train-amp-{amp}" / "config.json").read_text())["train"]
    pairs = statistics.median(r["pairs_per_s"] for r in rows)
    compute = sum(cfg["batch_size"] / r["pairs_per_s"] for r in rows)
    waited = sum(r["data_s"] for r in rows)
    result[f"amp_{amp}"] = {"pairs_per_s": round(pairs, 2), "rays_per_s": round(pairs * cfg["rays"], 1),
                            "peak_gpu_mem_mb": max(r.get("gpu_mem_mb", 0) for r in rows),
                            "data_wait_share": round(waited / (waited + compute), 4)}
print(json.dumps(result))
EOF

$PY benchmarks/quality.py --out "$OUT" --scenes "$SCENES" --preset "$PRESET" --device "$DEVICE" --minutes "$QUALITY_MINUTES" \
    --workers "$WORKERS" --curve-every 200
