"""``python -m services.supervisor FILE [--no-table] [--log-dir DIR]``: ``puppet launch``."""

import sys

from services.supervisor.foreground import main

if __name__ == "__main__":
    sys.exit(main())
