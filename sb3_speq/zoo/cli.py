"""``sb3-speq-zoo``: ``rl_zoo3``'s command line (and ``record_video``) with SPEQ registered, without the startup hook."""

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
