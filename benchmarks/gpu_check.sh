#!/usr/bin/env bash
# The GPU check: one script for a machine with a CUDA GPU, about ten minutes in all.
#   tests       the cuda-marked tests (exact resume on the GPU, eager and graphed; the copy
#               path reaching the encoder; the compiled update against the eager one);
#   throughput  updates/s and env-steps/s at the paper's sizes (actor and twin critics
#               4x300), batch 128 and 512, fp32 and bf16, with the GPU's measured GEMM peak;
#               the loop with batches copied from the host and gathered from the storage
#               mirrored on the GPU;
#   compile     the same, fp32, for the update through torch.compile (sac.compile=default)
#               and captured in CUDA graphs (sac.compile=reduce-overhead), batches gathered
#               on the GPU, timed after compilation;
#   learning    a short learning check: the default suite's reach check, on the GPU.
# Run from the repository root with the project installed (make test's .venv, or any
# environment with a CUDA build of torch 2.13.0):
#   bash benchmarks/gpu_check.sh [OUT_DIR [PART...]]
# (all parts by default; name some to rerun only those). Writes each part's output to
# OUT_DIR (default gpu-check/) and prints it.
set -uo pipefail
OUT=${1:-gpu-check}
shift || true
PARTS=${*:-tests throughput compile learning}
want() { [[ " $PARTS " == *" $1 "* ]]; }
PY=${PY:-$( [ -x .venv/bin/python ] && echo .venv/bin/python || echo python )}
mkdir -p "$OUT"
{
  date -u +%FT%TZ
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
  "$PY" -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda, torch.cuda.is_available())"
  git rev-parse HEAD 2>/dev/null || true
} | tee "$OUT/machine.txt"
status=0
PAPER=(--device cuda --hidden 300 --layers 4 --style paper --batches 128 512 --seconds 4
  --steps 600 --repeats 1)
if want tests; then
echo "== cuda tests" | tee "$OUT/tests.txt"
timeout 240 "$PY" -m pytest -q -m cuda tests/test_cuda.py 2>&1 | tee -a "$OUT/tests.txt" || status=1
fi
if want throughput; then
echo "== throughput, paper sizes" | tee "$OUT/throughput.txt"
timeout 180 "$PY" benchmarks/learner_throughput.py "${PAPER[@]}" --gathers host device 2>&1 \
  | tee -a "$OUT/throughput.txt" || status=1
fi
if want compile; then
echo "== throughput, paper sizes, compiled and graphed" | tee "$OUT/compile.txt"
timeout 300 "$PY" benchmarks/learner_throughput.py "${PAPER[@]}" --precisions fp32 \
  --compiles default reduce-overhead --gathers device 2>&1 | tee -a "$OUT/compile.txt" || status=1
fi
if want learning; then
echo "== learning check (reach, 15k steps, held-out layouts)" | tee "$OUT/learning.txt"
timeout 200 "$PY" -c "
from legion.train.config import resolve_config
from legion.train.lifelong import Learner
import tempfile
cfg = resolve_config('quick', ['agent=sac', 'stream=reach', 'steps_per_task=15000',
    'layout_mode=random', 'eval_every=5000', 'eval_layouts=20', 'checkpoint_every=0',
    'progress=false', 'tensorboard=false', 'seed=1', 'device=cuda'])
s = Learner(cfg, tempfile.mkdtemp() + '/reach').train()
curve = [(e['step'], e['success']['reach']) for e in s['evals']]
print('curve', curve, 'train_seconds', round(s['train_seconds'], 1))
print('PASS' if max(v for _, v in curve) >= 0.5 else 'FAIL')
" 2>&1 | tee -a "$OUT/learning.txt" || status=1
fi
exit $status
