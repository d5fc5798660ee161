"""``python -m rdjax``."""

from rdjax.cli import main

raise SystemExit(main())
