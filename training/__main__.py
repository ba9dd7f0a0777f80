"""``python -m training``: the ``rover-fdir`` command."""

import sys

from training.cli import main

sys.exit(main())
