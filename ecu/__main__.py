from ecu.cli import main

raise SystemExit(main())
