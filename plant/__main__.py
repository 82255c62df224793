from plant.cli import main

raise SystemExit(main())
