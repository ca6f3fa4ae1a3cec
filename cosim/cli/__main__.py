"""``python -m cosim.cli`` runs the command line (like ``python -m cosim``)."""

import sys

from cosim.cli import main

sys.exit(main())
