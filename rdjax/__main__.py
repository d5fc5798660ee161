from rdjax.cli import main

raise SystemExit(main())
