"""``python -m services.cli`` is ``fe2dem`` (the local deployment starts workers this way)."""

import sys

from services.cli import main

sys.exit(main())
