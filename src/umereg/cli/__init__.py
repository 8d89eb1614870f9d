"""The ``umereg`` command line.

Each sub-command lives in its own module and registers itself on ``app``; this package
only imports them. Bad input ends in a one-line error and a non-zero exit code.

The command modules import only typer and the standard library at module level (heavy
modules -- numpy, rich, torch, numba, the pipeline -- inside the command functions), so
``umereg --help`` stays fast; ``tests/test_startup.py`` checks it.
"""

from umereg.cli.app import app, main  # noqa: F401

# sub-commands (one import per module; each module adds its command to ``app``)
from umereg.cli import register_cmd  # noqa: E402,F401
from umereg.cli import demo_cmd  # noqa: E402,F401
from umereg.cli import bench_cmd  # noqa: E402,F401
from umereg.cli import kitti_pairs_cmd  # noqa: E402,F401
from umereg.cli import sem_cmd  # noqa: E402,F401
from umereg.cli import simulate_cmd  # noqa: E402,F401
from umereg.cli import train_cmd  # noqa: E402,F401
from umereg.cli import warmup_cmd  # noqa: E402,F401
from umereg.cli import bench_speed_cmd  # noqa: E402,F401
from umereg.cli import scaling_cmd  # noqa: E402,F401
from umereg.cli import batch_cmd  # noqa: E402,F401
from umereg.cli import loops_cmd  # noqa: E402,F401
