"""
Run Stable-Baselines3's own SAC tests with SPEQ in SAC's place.

SB3's test suite ships in its source distribution, not in the wheel. Fetch the one matching the
installed SB3, then run the SAC tests of every module that uses SAC:

    pip download --no-deps --no-binary :all: stable-baselines3==2.9.2 -d /tmp/sb3 && tar xzf /tmp/sb3/*.tar.gz -C /tmp/sb3
    python benchmarks/sb3_sac_suite.py /tmp/sb3/stable_baselines3-2.9.2/tests

``stable_baselines3.SAC`` is replaced, before the test modules import it, by a SPEQ subclass
with SAC's ``learning_starts=100`` and small phases (F = 100, N = 20), so that phases really run
inside SB3's tests. Tests are selected with ``-k "SAC or sac"``; extra arguments go to pytest.
The expected failures, and why each follows from SPEQ's design, are listed in ``docs/speq.md``.
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
from pathlib import Path

PLUGIN = '''
import stable_baselines3
import stable_baselines3.sac
from sb3_speq import SPEQ


class SAC(SPEQ):
    """SPEQ with SAC's learning_starts and phases small enough to run inside SB3's short tests."""

    def __init__(self, policy, env, *args, learning_starts=100, stabilization_freq=100, stabilization_steps=20, **kwargs):
        super().__init__(policy, env, *args, learning_starts=learning_starts, stabilization_freq=stabilization_freq,
                         stabilization_steps=stabilization_steps, **kwargs)


stable_baselines3.SAC = SAC
stable_baselines3.sac.SAC = SAC
'''

MODULES = [
    "test_run.py",
    "test_save_load.py",
    "test_train_eval_mode.py",
    "test_deterministic.py",
    "test_predict.py",
    "test_callbacks.py",
    "test_cnn.py",
    "test_dict_env.py",
    "test_her.py",
    "test_sde.py",
    "test_vec_normalize.py",
    "test_custom_policy.py",
    "test_n_step_replay.py",
    "test_spaces.py",
    "test_tensorboard.py",
    "test_identity.py",
    "test_gae.py",
]


def main() -> int:
    if len(sys.argv) < 2 or not Path(sys.argv[1]).is_dir():
        print(__doc__)
        return 2
    tests = Path(sys.argv[1])
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "sac_is_speq.py").write_text(PLUGIN)
        modules = [str(tests / m) for m in MODULES if (tests / m).exists()]
        command = [
            sys.executable,
            "-m",
            "pytest",
            "-p",
            "sac_is_speq",
            "-k",
            "SAC or sac",
            "-q",
            "-rf",
            "--rootdir",
            str(tests),
        ]
        command += ["-o", "addopts=", "-p", "no:cacheprovider", *modules, *sys.argv[2:]]
        env = {"PYTHONPATH": tmp, "SDL_VIDEODRIVER": "dummy", "OMP_NUM_THREADS": "1", **_environ()}
        return subprocess.call(command, cwd=tmp, env=env)


def _environ() -> dict[str, str]:
    import os

    return {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH",)}


if __name__ == "__main__":
    sys.exit(main())
