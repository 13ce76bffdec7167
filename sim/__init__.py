"""The simulated world: the true plant (dynamics plus pneumatics) and, later, device emulators."""
