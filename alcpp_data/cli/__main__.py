"""``python -m alcpp_data.cli`` runs the ``alcpp-data`` command."""

import sys

from . import main

sys.exit(main())
