"""``python -m hw.fakebus``: run the fake servo bus (see :mod:`hw.fakebus.cli`)."""

import sys

from hw.fakebus.cli import main

sys.exit(main())
