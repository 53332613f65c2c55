from dslam.cli import main

raise SystemExit(main())
