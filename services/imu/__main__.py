from services.imu.service import main

raise SystemExit(main())
