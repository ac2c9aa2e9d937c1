"""``python -m trajrep``: the same as the ``trajrep`` console script."""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
