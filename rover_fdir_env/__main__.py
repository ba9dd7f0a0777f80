"""``python -m rover_fdir_env``: the ``rover-fdir`` command."""

import sys

from .cli import main

sys.exit(main())
