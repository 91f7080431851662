"""``python -m atlasseg``: the command-line interface (same as the ``atlasseg`` script)."""

import sys

from atlasseg.core.cli import main

sys.exit(main())
