from services.lqg.service import main

raise SystemExit(main())
