"""``python -m rover_fdir_env``: the ``rover-fdir`` command.

The command is part of the application layer (``training.cli``), which sits above this package.
So that no arrow runs upward, this script does not import it: it runs the ``rover-fdir``
console script that the installed distribution declares, exactly as the ``rover-fdir``
executable does.
"""

import sys
from importlib.metadata import entry_points

(command,) = entry_points(group="console_scripts", name="rover-fdir")
sys.exit(command.load()())
