"""`python -m vacgrasp_jax`: the `vacgrasp` command line."""

import sys

from vacgrasp_jax.cli import main

if __name__ == "__main__":
    sys.exit(main())
