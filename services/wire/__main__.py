from services.wire.service import main

raise SystemExit(main())
