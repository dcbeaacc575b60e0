"""``python -m nvmg_warp.cli``: the same as the ``nvmg-warp`` command."""

from . import console_main

console_main()
