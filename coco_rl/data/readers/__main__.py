"""``python -m coco_rl.data.readers convert ...``: see :mod:`coco_rl.data.readers.convert`."""

import sys

from .convert import main

if __name__ == "__main__":
    sys.exit(main())
