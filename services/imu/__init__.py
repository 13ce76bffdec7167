"""imu: both BNO055s -> imu/{device}/raw and imu/angles. Not yet built (devices issue)."""
