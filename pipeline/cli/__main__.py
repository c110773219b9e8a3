"""``python -m dogmflow.pipeline.cli``: the ``dogmflow`` command, as ``torchrun -m`` starts it."""

import sys

from . import main

sys.exit(main())
