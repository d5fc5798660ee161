"""``python -m rdjax.bench``."""

from rdjax.bench import main

raise SystemExit(main())
