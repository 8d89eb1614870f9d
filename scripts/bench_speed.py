"""Peers' speed on real KITTI pairs (docs/timings.md, "Peers"): ``umereg bench-speed`` by another name.

    .venv/bin/python scripts/bench_speed.py --runs 2 [--all] [--threads 2] [--pause-pids PID,...] [--out runs/bench_speed]

Same options as ``umereg bench-speed --help``.
"""

import sys

from umereg.cli import main
from umereg.cli import bench_speed_cmd  # noqa: F401  (registers the command until cli/__init__ imports it)

if __name__ == "__main__":
    sys.argv = [sys.argv[0], "bench-speed", *sys.argv[1:]]
    main()
