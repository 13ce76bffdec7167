"""mocap: OptiTrack NatNet -> mocap/{body}/pose and mocap/angle (services.mocap.service)."""
