#!/usr/bin/env bash
# Device checks on a machine with a CUDA GPU; never part of CI. About 5 minutes on one H100.
#   1. the tests of the phase, the critics, the schedule and the accounting, on the default device
#      (SPEQ's device="auto" is CUDA there): eager against compiled (CUDA graphs), fast against reference;
#   2. the phase benchmark on CUDA (reference update against eager and compiled), JSON to $OUT.
set -euo pipefail
cd "$(dirname "$0")/.."
python -c "import torch; assert torch.cuda.is_available(), 'no CUDA device'; print(torch.__version__, torch.cuda.get_device_name())"
python -m pytest -q -x -p no:cacheprovider tests/test_fast_phase.py tests/test_stabilization.py tests/test_dropout.py \
    tests/test_dropin.py tests/test_accounting.py tests/test_schedule.py tests/test_checkpoints.py tests/test_mask_independence.py
python benchmarks/stabilization_speed.py --device cuda --updates 2000 --repeats 5 \
    --json "${OUT:-/tmp}/stabilization_speed_cuda.json"
