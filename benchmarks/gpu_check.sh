#!/usr/bin/env bash
# The GPU check, one script of at most ~8 minutes on a machine with CUDA (torch with CUDA and the
# package built in place: `make dev`, then run from the repository root):
#   1. the tests that exercise the device paths (networks, voting, predictor, training) on CUDA;
#   2. voting on CUDA (goal <= 1 ms per view) and inference of the systems up to 1280x720, one and two
#      stages, on CUDA and on the host CPU;
#   3. the thesis's Parallel-18 (full width, stride 8, from scratch: no download) trained for a few minutes
#      at TOD's full resolution on synthetic data, with s/epoch and the accuracy it reached.
# Numbers go to $OUT (default runs/gpu_check); copy them into benchmarks/RESULTS.md naming the card.
set -uo pipefail
cd "$(dirname "$0")/.."
export PYTHONPATH=${PYTHONPATH:-python}
PY=${PY:-python3}
OUT=${OUT:-runs/gpu_check}
MINUTES=${MINUTES:-3}
mkdir -p "$OUT"
{ nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv; $PY -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda, torch.cuda.get_device_name(0))"; } | tee "$OUT/device.txt"
timeout 150 $PY -m pytest -q tests/test_nets.py tests/test_voting.py tests/test_predictor.py 2>&1 | tail -3 | tee "$OUT/tests.txt"
timeout 120 $PY - <<'PY' 2>&1 | tee "$OUT/voting_cuda.txt"
import statistics, time, torch
from mvpvnet.voting.ransac import ransac_voting
from mvpvnet.nets.losses import vector_field_target
dev = torch.device("cuda")
for H, W, r in ((180, 320, 35), (360, 640, 80), (720, 1280, 160)):
    yy, xx = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    mask = (((yy - H / 2) ** 2 + (xx - W / 2) ** 2) < r ** 2)[None]
    kp = torch.tensor([[[W / 2 + 10.0 * k, H / 2 - 5.0 * k] for k in range(9)]])
    field = vector_field_target(mask[:, None], kp[:, None])[:, 0]
    mask, field = mask.to(dev), field.to(dev)
    ts = []
    for i in range(12):
        torch.cuda.synchronize(); t0 = time.perf_counter()
        ransac_voting(mask, field, seed=0)
        torch.cuda.synchronize(); ts.append((time.perf_counter() - t0) * 1e3)
    print(f"ransac_voting cuda {W}x{H}, {int(mask.sum())} px: median {statistics.median(ts[2:]):.2f} ms (goal <= 1 ms)")
PY
timeout 180 $PY benchmarks/bench_inference.py --quick --device cuda 2>&1 | tee "$OUT/inference.txt"
timeout 240 $PY benchmarks/bench_inference.py --quick --no-neighbour 2>&1 | tee "$OUT/inference_cpu.txt"
# Parallel-18 at 1280x720 for $MINUTES minutes, then its held-out numbers
DATA=$OUT/data
timeout 120 $PY -m mvpvnet.cli.synth "$DATA" --objects mug_0 --textures 0 1 2 3 --poses 2 --frames 12 --scale 1.0 \
  --texture-per-pose --workers 4 --quiet
timeout 300 $PY -m mvpvnet.cli.train --config configs/parallel18.yaml data.root="$DATA" data.object=mug_0 \
  data.test_texture=0 model.pretrained=null train.max_minutes="$MINUTES" train.val_every=1000 \
  data.max_val_samples=8 train.out_dir="$OUT" name=pr18 train.overwrite=true 2>&1 | tail -5 | tee "$OUT/train.txt"
$PY - "$OUT/pr18/last.pt" <<'PY' | tee -a "$OUT/train.txt"
import sys, torch
ck = torch.load(sys.argv[1], map_location="cpu", weights_only=False)
print(f"{ck['global_step']} steps, {ck['epoch']} epochs in {ck['train_seconds']:.0f} s: "
      f"{ck['train_seconds'] / max(ck['epoch'], 1):.1f} s/epoch at 1280x720")
PY
timeout 120 $PY -m mvpvnet.cli.evaluate --checkpoint "$OUT/pr18/best.pt" --data "$DATA" --out "$OUT/pr18/eval" \
  --max-samples 12 2>&1 | tail -12 | tee "$OUT/eval.txt"
