from transfusionodom.cli import main

raise SystemExit(main())
