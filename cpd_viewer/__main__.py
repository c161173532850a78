from cpd_viewer.cli import main

raise SystemExit(main())
