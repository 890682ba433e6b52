"""``python -m alcpp_data`` runs the ``alcpp-data`` command."""

import sys

from .cli import main

sys.exit(main())
