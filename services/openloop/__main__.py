from services.openloop.service import main

raise SystemExit(main())
