from rdjax.bench import main

raise SystemExit(main())
