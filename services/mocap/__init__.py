"""mocap: NatNet -> mocap/{body}/pose and mocap/angle. Not yet built (devices issue)."""
