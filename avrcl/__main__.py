from avrcl.cli import main

raise SystemExit(main())
