from services.valves.service import main

raise SystemExit(main())
