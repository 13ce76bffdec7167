from services.mocap.service import main

raise SystemExit(main())
