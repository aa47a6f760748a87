from torchtrack.cli import main

raise SystemExit(main())
