"""``python -m atlasseg.core.cli`` (``python -m atlasseg`` is the same)."""

from atlasseg.core.cli import main

raise SystemExit(main())
