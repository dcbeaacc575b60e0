"""``python -m nvmg_warp.cli``: the same as the ``nvmg-warp`` command."""

from . import console_main

if __name__ == "__main__":  # not again in a spawned worker (generate's writer processes)
    console_main()
