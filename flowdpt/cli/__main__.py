"""``python -m flowdpt.cli`` and ``torchrun -m flowdpt.cli train``: the same as the ``flowdpt`` executable."""
import sys

from . import main

if __name__ == "__main__":
    sys.exit(main())
