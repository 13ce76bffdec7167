"""openloop: the scenario's pressure waveform as valves/command (the thesis's open-loop tests)."""
