"""Device emulators answering on the same bus interfaces as the real chips."""
