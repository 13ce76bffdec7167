"""imu: both BNO055s -> imu/{device}/raw and imu/angles (services.imu.service)."""
