"""``python -m racon_warp.cli``: the ``racon`` command."""

import sys

from .main import main

sys.exit(main())
