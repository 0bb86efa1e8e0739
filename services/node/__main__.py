"""``python -m services.node SPEC.json`` runs one service (the supervisor starts them so)."""

import sys

from services.runtime.entry import main

if __name__ == "__main__":
    sys.exit(main())
