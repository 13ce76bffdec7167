"""softfuse recordings: MCAP files of softfuse messages (written by import and log, read by
replay, report and sysid)."""
