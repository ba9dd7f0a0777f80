"""``python -m rover_fdir_env``: the ``rover-fdir`` command."""

import sys

from training.cli import main  # the entry script names the application; no module imports it

sys.exit(main())
