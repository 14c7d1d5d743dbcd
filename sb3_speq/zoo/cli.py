"""
``sb3-speq-zoo``: RL Zoo's command line with SPEQ registered, for environments without the
startup hook. Same sub-commands and flags as ``rl_zoo3`` plus ``record_video``::

    sb3-speq-zoo train --algo speq --env Hopper-v5
    sb3-speq-zoo enjoy --algo speq --env Hopper-v5 -f logs/
    sb3-speq-zoo record_video --algo speq --env Hopper-v5 -f logs/ -n 1000
"""

from __future__ import annotations

import runpy
import sys


def main() -> None:
    from sb3_speq.zoo import register

    register()
    if len(sys.argv) > 1 and sys.argv[1] == "record_video":
        del sys.argv[1]
        runpy.run_module("rl_zoo3.record_video", run_name="__main__", alter_sys=True)
        return
    from rl_zoo3.cli import main as zoo_main

    zoo_main()


if __name__ == "__main__":
    main()
