#!/usr/bin/env bash
# The GPU check, one command on a machine with a CUDA device and a CUDA build of torch + triton:
#   bash benchmarks/gpu.sh [OUT]        (OUT: folder for the logs and JSON, default gpu-results)
# 1. the tests marked `cuda` (the torch backend on CUDA, the triton backend against it);
# 2. benchmarks/network.py on CUDA in fp32 and bf16, once per backend (torch, triton);
# 3. training throughput (benchmarks/training.py --throughput: multistaged steps of batch 32)
#    in fp32 and under bf16 autocast, once per backend.
# Every step runs even when one before it failed; the exit status says whether any failed.
set -uo pipefail
cd "$(dirname "$0")/.."
out=${1:-gpu-results}
mkdir -p "$out"
rc=0
step() {  # step NAME COMMAND...: run, keep the log, remember a failure
  local name=$1; shift
  echo "== $name: $*" | tee "$out/$name.log"
  "$@" 2>&1 | tee -a "$out/$name.log"
  local s=${PIPESTATUS[0]}
  [ "$s" -eq 0 ] || { echo "== $name failed (exit $s)"; rc=1; }
}
step device nvidia-smi
step versions python -c "import torch, triton; print('torch', torch.__version__, 'cuda', \
torch.version.cuda, 'triton', triton.__version__, torch.cuda.get_device_name(0))"
step tests python -m pytest -q -m cuda tests
for b in torch triton; do
  step "network_$b" python benchmarks/network.py --device cuda --backend "$b" \
    --precision fp32 bf16 --repeat 5 --json "$out/network_$b.json"
  step "training_$b" env MINKUNEXT_SPARSE_BACKEND="$b" python benchmarks/training.py \
    --throughput --device cuda
  step "training_${b}_bf16" env MINKUNEXT_SPARSE_BACKEND="$b" python benchmarks/training.py \
    --throughput --device cuda --amp bf16
done
exit $rc
