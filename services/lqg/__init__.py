"""lqg: the LQG controller -> valves/command. Not yet built (control issue)."""
