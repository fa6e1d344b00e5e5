"""Process-wide counters, rendered in the Prometheus text format for /metrics."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field


@dataclass
class Metrics:
    sessions_active: int = 0
    connections_active: int = 0
    sessions_started_total: int = 0
    sessions_refused_total: int = 0
    frames_sent_total: int = 0
    frames_dropped_total: int = 0
    udp_datagrams_sent_total: int = 0
    errors_total: Counter[str] = field(default_factory=Counter)

    def render(self) -> str:
        lines = []
        for name, kind, value in (
            ("sessions_active", "gauge", self.sessions_active),
            ("connections_active", "gauge", self.connections_active),
            ("sessions_started_total", "counter", self.sessions_started_total),
            ("sessions_refused_total", "counter", self.sessions_refused_total),
            ("frames_sent_total", "counter", self.frames_sent_total),
            ("frames_dropped_total", "counter", self.frames_dropped_total),
            ("udp_datagrams_sent_total", "counter", self.udp_datagrams_sent_total),
        ):
            lines += [f"# TYPE gesturestream_{name} {kind}", f"gesturestream_{name} {value}"]
        lines.append("# TYPE gesturestream_errors_total counter")
        for code, count in sorted(self.errors_total.items()):
            lines.append(f'gesturestream_errors_total{{code="{code}"}} {count}')
        return "\n".join(lines) + "\n"
