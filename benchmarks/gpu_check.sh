#!/usr/bin/env bash
# The GPU path in one command, on a machine where torch sees a GPU (under 8 minutes):
#
#     bash benchmarks/gpu_check.sh [PYTHON]        # PYTHON defaults to .venv/bin/python
#
# 1. the cuda tests (tests/test_device.py: training on cuda, resuming on the CPU and back,
#    evaluation on cuda with both collectors, the sampler's noise equal to the CPU draw);
# 2. policy latency, K=1 / K=2 / naive pair, on the CPU and on cuda back to back (same machine);
# 3. a short evaluation of the shipped needle checkpoint with device=cuda, and the same on the
#    CPU, and whether their episodes agree (GPU kernels round differently: counts may differ).
# Everything it prints goes to $OUT (default /tmp/gpu_check) as well.
set -uo pipefail
PY=${1:-.venv/bin/python}
OUT=${OUT:-/tmp/gpu_check}
mkdir -p "$OUT"
export PYTHONPATH=${PYTHONPATH:-$PWD}
status=0
step() { echo; echo "== $*"; }
{
  step "torch and the GPU"
  "$PY" -c "import torch; assert torch.cuda.is_available(), 'torch sees no GPU: install a CUDA build (make test TORCH_SPEC=...)'; print(torch.__version__, torch.version.cuda, torch.cuda.get_device_name(0))" || exit 1

  step "cuda tests"
  timeout 240 "$PY" -m pytest -q -p no:warnings tests/test_device.py -rs || status=1

  for device in cpu cuda; do
    step "policy latency, $device"
    timeout 120 "$PY" benchmarks/policy_latency.py --variant pi05 --repeats 30 --threads 2 --device $device || status=1
  done

  for device in cuda cpu; do
    step "evaluate checkpoints/pi0_needle.pt, 2 episodes, device=$device"
    ( time timeout 150 "$PY" -m tdhd_rl.evaluate checkpoint=checkpoints/pi0_needle.pt strategy=tdhd_pi0_needle \
        episodes=2 num_envs=2 threads=2 video.episodes=0 device=$device out_dir="$OUT/evaluate_$device" ) || status=1
    cat "$OUT/evaluate_$device/episodes.csv" 2>/dev/null
  done
  step "episodes.csv, cuda vs cpu"
  if cmp -s "$OUT/evaluate_cuda/episodes.csv" "$OUT/evaluate_cpu/episodes.csv"; then echo "identical"; else echo "different (GPU rounding; compare the rates, not the counts)"; fi

  step "result"
  if [ $status -eq 0 ]; then echo "GPU check passed"; else echo "GPU check FAILED (see above)"; fi
  exit $status
} 2>&1 | tee "$OUT/gpu_check.log"
exit ${PIPESTATUS[0]}
