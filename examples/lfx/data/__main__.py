"""``python -m lfx.data verify <root>`` (see :mod:`lfx.data.verify`)."""

import sys

from .verify import main

sys.exit(main())
