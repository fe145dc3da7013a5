from lit.cli import main

raise SystemExit(main())
