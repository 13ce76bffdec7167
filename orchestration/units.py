"""systemd unit files for one host's services (``softfuse units HOST``)."""

from __future__ import annotations

import shlex

from orchestration.hosts import Deployment, HostSpec, host_processes

TEMPLATE = """\
[Unit]
Description=softfuse {name} on {host}
After=network-online.target{after}
Wants=network-online.target

[Service]
Type=simple
ExecStart={exec_start}
Restart=on-failure
RestartSec=1
KillSignal=SIGTERM
TimeoutStopSec=3
User=softfuse
SupplementaryGroups=i2c spi gpio

[Install]
WantedBy=multi-user.target
"""


def units(deployment: Deployment, host: str, spec: HostSpec) -> dict[str, str]:
    """File name -> unit text, one per service (and the router where the host runs one)."""
    after = " softfuse-router.service" if spec.router else ""
    return {
        f"softfuse-{name}.service": TEMPLATE.format(
            name=name, host=host, after="" if name == "router" else after,
            exec_start=shlex.join(argv),
        )
        for name, argv in host_processes(deployment, host, spec)
    }
