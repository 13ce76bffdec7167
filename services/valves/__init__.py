"""valves: MCP4728 + ITV1030 safety service. Not yet built (devices issue)."""
