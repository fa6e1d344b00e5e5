"""Process-wide counters, rendered in the Prometheus text format for /metrics."""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np


class Reservoir:
    """The last ``size`` values in a ring buffer: bounded memory, recent quantiles."""

    def __init__(self, size: int = 65_536) -> None:
        self._values = np.zeros(size)
        self._count = 0

    def add(self, value: float) -> None:
        self._values[self._count % self._values.size] = value
        self._count += 1

    @property
    def count(self) -> int:
        return self._count

    def quantiles(self, qs: tuple[float, ...] = (0.5, 0.9, 0.95, 0.99, 1.0)) -> dict[float, float]:
        filled = self._values[: min(self._count, self._values.size)]
        if not filled.size:
            return {}
        return {q: float(np.quantile(filled, q)) for q in qs}


@dataclass
class Metrics:
    sessions_active: int = 0
    connections_active: int = 0
    connections_lost_total: int = 0  # closed by the peer (reset, vanished) before the session's end
    sessions_started_total: int = 0
    sessions_refused_total: int = 0
    sessions_shed_total: int = 0  # speech sessions ended with server_busy because inference fell behind
    frames_sent_total: int = 0
    frames_dropped_total: int = 0
    udp_datagrams_sent_total: int = 0
    vmc_bundles_sent_total: int = 0
    livelinkface_packets_sent_total: int = 0
    livelinkface_packets_received_total: int = 0  # whole packets from phones (serve --livelinkface-port)
    livelinkface_packets_dropped_total: Counter[str] = field(default_factory=Counter)  # by reason
    words_late_total: int = 0  # ASR words that came after their frames were made
    # Connections without a session (TLS handshake, HTTP upgrade, no start yet) and those
    # refused at accept over a cap (server/accept_gate.py): set before each render.
    connections_waiting: int = 0
    connections_refused_at_accept_total: int = 0
    tls_handshakes_failed_total: int = 0
    errors_total: Counter[str] = field(default_factory=Counter)
    # Realtime frames: send time minus due time (start + n / fps), seconds.
    frame_lateness: Reservoir = field(default_factory=Reservoir)
    # Speech frames: departure minus the arrival of the audio sample at the frame's instant
    # (end to end), and minus the arrival of the last sample the frame needed (compute).
    speech_latency: Reservoir = field(default_factory=Reservoir)
    speech_compute_latency: Reservoir = field(default_factory=Reservoir)
    speech_pacing_lateness: Reservoir = field(default_factory=Reservoir)  # realtime: departure - due
    # Realtime: a frame's arrival from inference minus its due time (negative: early, as
    # it should be). Its tail says whether late frames were late out of the model (this
    # high too) or held up on the loop (this low, pacing lateness high).
    speech_ready_lateness: Reservoir = field(default_factory=Reservoir)
    speech_first_frame_latency: Reservoir = field(default_factory=lambda: Reservoir(4096))
    encoder_seconds: Reservoir = field(default_factory=Reservoir)  # one batched encoder call
    encoder_batch: Reservoir = field(default_factory=Reservoir)
    decoder_seconds: Reservoir = field(default_factory=Reservoir)  # one batched decoder step
    decoder_batch: Reservoir = field(default_factory=Reservoir)
    inference_pass_seconds: Reservoir = field(default_factory=Reservoir)  # one runner pass that did work
    # The busiest inference worker's share of its time in passes (last 2 s), and what it
    # measures one speech session to cost: set by the speech source before each render.
    inference_load_share: float | None = None
    inference_session_share: float | None = None
    # The server's own gauges (set before each render by server/app.GestureServer).
    sessions_by_source: Counter[str] = field(default_factory=Counter)
    sessions_held: int = 0  # admission slots taken (sessions starting or running)
    max_sessions: int = 0
    draining: bool = False  # SIGTERM received: no new sessions
    ready: bool = True  # what /readyz answers
    # Called before each render: whoever owns a gauge read from elsewhere brings it up to date.
    before_render: list[Callable[[], None]] = field(default_factory=list)

    def render(self) -> str:
        for refresh in self.before_render:
            refresh()
        return "\n".join([*self._scalar_lines(), *self._labelled_lines(), *self._summary_lines()]) + "\n"

    def _scalar_lines(self) -> list[str]:
        lines = []
        for name, kind, value in (
            ("sessions_active", "gauge", self.sessions_active),
            ("connections_active", "gauge", self.connections_active),
            ("connections_lost_total", "counter", self.connections_lost_total),
            ("sessions_started_total", "counter", self.sessions_started_total),
            ("sessions_refused_total", "counter", self.sessions_refused_total),
            ("sessions_shed_total", "counter", self.sessions_shed_total),
            ("frames_sent_total", "counter", self.frames_sent_total),
            ("frames_dropped_total", "counter", self.frames_dropped_total),
            ("udp_datagrams_sent_total", "counter", self.udp_datagrams_sent_total),
            ("vmc_bundles_sent_total", "counter", self.vmc_bundles_sent_total),
            ("livelinkface_packets_sent_total", "counter", self.livelinkface_packets_sent_total),
            ("livelinkface_packets_received_total", "counter", self.livelinkface_packets_received_total),
            ("words_late_total", "counter", self.words_late_total),
            ("connections_waiting", "gauge", self.connections_waiting),
            ("connections_refused_at_accept_total", "counter", self.connections_refused_at_accept_total),
            ("tls_handshakes_failed_total", "counter", self.tls_handshakes_failed_total),
            ("sessions_held", "gauge", self.sessions_held),
            ("max_sessions", "gauge", self.max_sessions),
            ("draining", "gauge", int(self.draining)),
            ("ready", "gauge", int(self.ready)),
        ):
            lines += [f"# TYPE gesturestream_{name} {kind}", f"gesturestream_{name} {value}"]
        for name, share in (
            ("inference_load_share", self.inference_load_share),
            ("inference_session_share", self.inference_session_share),
        ):
            if share is not None:
                lines += [f"# TYPE gesturestream_{name} gauge", f"gesturestream_{name} {share:.6f}"]
        return lines

    def _labelled_lines(self) -> list[str]:
        lines = ["# TYPE gesturestream_sessions gauge"]  # live sessions by source, for an autoscaler
        for source, count in sorted(self.sessions_by_source.items()):
            lines.append(f'gesturestream_sessions{{source="{source}"}} {count}')
        lines.append("# TYPE gesturestream_errors_total counter")
        for code, count in sorted(self.errors_total.items()):
            lines.append(f'gesturestream_errors_total{{code="{code}"}} {count}')
        lines.append("# TYPE gesturestream_livelinkface_packets_dropped_total counter")
        for reason, count in sorted(self.livelinkface_packets_dropped_total.items()):
            lines.append(f'gesturestream_livelinkface_packets_dropped_total{{reason="{reason}"}} {count}')
        return lines

    def _summary_lines(self) -> list[str]:
        lines = ["# TYPE gesturestream_frame_send_lateness_seconds summary"]
        for quantile, seconds in self.frame_lateness.quantiles().items():
            lines.append(f'gesturestream_frame_send_lateness_seconds{{quantile="{quantile:g}"}} {seconds:.6f}')
        lines.append(f"gesturestream_frame_send_lateness_seconds_count {self.frame_lateness.count}")
        for name, reservoir in (
            ("speech_frame_latency_seconds", self.speech_latency),
            ("speech_frame_compute_latency_seconds", self.speech_compute_latency),
            ("speech_first_frame_latency_seconds", self.speech_first_frame_latency),
            ("speech_pacing_lateness_seconds", self.speech_pacing_lateness),
            ("speech_frame_ready_lateness_seconds", self.speech_ready_lateness),
            ("encoder_call_seconds", self.encoder_seconds),
            ("encoder_batch_sessions", self.encoder_batch),
            ("decoder_step_seconds", self.decoder_seconds),
            ("decoder_batch_sessions", self.decoder_batch),
            ("inference_pass_seconds", self.inference_pass_seconds),
        ):
            lines.append(f"# TYPE gesturestream_{name} summary")
            for quantile, number in reservoir.quantiles().items():
                lines.append(f'gesturestream_{name}{{quantile="{quantile:g}"}} {number:.6f}')
            lines.append(f"gesturestream_{name}_count {reservoir.count}")
        return lines
