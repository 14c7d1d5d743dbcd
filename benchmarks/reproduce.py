"""
Reproduce the paper's comparisons: run systems x environments x seeds, one CSV row per evaluation,
then Table 1, the figures and aggregate metrics (IQM with bootstrap confidence intervals).

    # run (resumable: finished runs are skipped), then report
    python benchmarks/reproduce.py run --envs Hopper-v5 InvertedDoublePendulum-v5 \\
        --systems sac droq speq --seeds 0 1 2 --steps 5000 --scale 0.1 --workers 2 --out results/cpu
    python benchmarks/reproduce.py report --out results/cpu

    # the paper's full settings (300k steps, F = 10k, N = 75k), e.g. on a GPU machine
    python benchmarks/reproduce.py run --envs Hopper-v5 Walker2d-v5 Ant-v5 Humanoid-v5 \\
        --systems sac droq redq smr_sac smr_redq speq --seeds 0 1 2 3 4 --steps 300000 --device cuda

    # Figure 3: every system stopped at SPEQ's gradient budget
    python benchmarks/reproduce.py run --systems sac droq redq speq --budget-of speq --steps 300000 ...

    # a variant of a preset: constructor arguments that win over the preset's, saved and reported
    # as <system>+<tag> (here speq_adaptive+warmup35k)
    python benchmarks/reproduce.py run --systems speq_adaptive --set "early_stopping=dict(min_steps=35000)" \
        --tag warmup35k ...

    # a variant of an environment: gym.make arguments for training and evaluation (here Ant without
    # the contact forces in its observation, as the paper's Ant-v2 had them: all zero)
    python benchmarks/reproduce.py run --envs Ant-v5 --systems speq --env-set include_cfrc_ext_in_observation=False \
        --tag nocfrc ...

``--scale`` shrinks the random start steps, F, N and the evaluation interval together; ``--steps``
is the number of env steps itself. Evaluation as in the paper: every 1,000 env steps (scaled), 10
deterministic episodes on a separate env. Every figure and table is labelled with the scale it ran at.

A run is checkpointed under ``<out>/checkpoints/<run>/`` at each evaluation and continues from there when
started again. ``kill -USR1 <pid>`` (every process that trains a run: ``pkill -USR1 -f "reproduce.py run"``)
checkpoints it after the env step in progress, and it trains on: do it before a machine is taken away.
``status --out DIR`` lists every run there, done or in progress, with its env steps and last score so far
(``--export DIR2`` writes each unfinished run's evaluations so far as CSVs).
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the harness package beside this script, however it starts

from harness.cli import main

if __name__ == "__main__":
    main(__doc__)
