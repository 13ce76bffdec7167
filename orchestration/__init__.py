"""Deployment: hosts.toml, the supervisor, the router, systemd units and the ``softfuse`` CLI."""
