"""valves: MCP4728 + ITV1030 under the safety logic of services.valves.safety."""
