"""``python -m service.cli``: the ``standstill`` command."""

import sys

from . import main

sys.exit(main())
