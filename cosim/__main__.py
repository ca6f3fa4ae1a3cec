"""``python -m cosim`` runs the command line.

SIGINT/SIGTERM handlers come first, before anything heavy is imported
(:func:`cosim.cli.boundary.early_handlers`): a signal during start-up ends
the process with status 130/143 and one line, never a traceback.
"""

import signal
import sys


def _early(signum, frame):  # noqa: ARG001 - until cosim.cli installs its own
    import os

    os.write(2, b"cosim: interrupted\n")
    os._exit(128 + signum)


signal.signal(signal.SIGINT, _early)
signal.signal(signal.SIGTERM, _early)

from cosim.cli import main  # noqa: E402 - after the handlers, on purpose

sys.exit(main())
