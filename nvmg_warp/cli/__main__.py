"""``python -m nvmg_warp.cli``: the same as the ``nvmg-warp`` command."""

import sys

from . import main

sys.exit(main())
