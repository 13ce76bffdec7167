"""The services of the robot: name -> the module whose ``main(argv)`` runs it.

Names only (modules are imported when a service is started), so listing them loads nothing.
The simulator adds its own (``sim.catalog``); ``orchestration.catalog`` is the union.
"""

from __future__ import annotations

SERVICES: dict[str, str] = {
    "monitor": "services.monitor.service",
    "fusion": "services.fusion.service",
    "chain_fusion": "services.fusion.chain_service",
    "imu": "services.imu.service",
    "chain_imu": "services.imu.chain_service",
    "wire": "services.wire.service",
    "chain_wire": "services.wire.chain_service",
    "valves": "services.valves.service",
    "mocap": "services.mocap.service",
    "lqg": "services.lqg.service",
    "chain_lqg": "services.lqg.chain_service",
}
