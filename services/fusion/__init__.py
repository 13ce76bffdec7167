"""fusion: the REKF and its peers (KF, EKF, UKF) over aligned sensor streams -> state/estimate."""
