"""``python -m avrcl.service serve|submit|status|cancel|jobs``."""

import sys

from .cli import main

# The guard matters: spawned worker processes import the main module again.
if __name__ == "__main__":
    sys.exit(main())
