"""The monitor service: counts every valid message per key and prints a line per period."""

from __future__ import annotations

import msgspec

from schemas import Message
from services.runtime import Service, run_service


class MonitorService(Service):
    """Validates and counts everything on a key expression; reports in its Health."""

    NAME = "monitor"
    DESCRIPTION = "Subscribe to softfuse keys, validate every message, report rates and drops."

    class Params(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
        keys: str = "**"  # relative key expression under softfuse/{robot}/
        report_s: float = 5.0  # print a summary this often (0: never)

    def __init__(self, node, params: Params) -> None:  # noqa: ANN001
        super().__init__(node, params)
        node.subscribe(params.keys, self._on_message)

    def _on_message(self, key: str, message: Message) -> None:
        """Counting happens in the runtime; nothing else to do per message."""

    def run(self) -> None:
        if self.params.report_s <= 0.0:
            self.node.stop.wait()
            return
        for _ in self.node.every(1.0 / self.params.report_s):
            print(self.summary(), flush=True)

    def summary(self) -> str:
        health = self.node.health()
        rows = [f"monitor: {len(health.received)} keys"]
        for key in sorted(set(health.received) | set(health.decode_errors)):
            rows.append(
                f"  {key}: {health.received.get(key, 0)} ok"
                f", {health.rate_hz.get(key, 0.0):.1f} Hz"
                f", {health.dropped.get(key, 0)} lost"
                f", {health.decode_errors.get(key, 0)} undecodable"
            )
        return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    return run_service(MonitorService, argv)
