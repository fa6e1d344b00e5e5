"""The flood and churn harnesses (`gesturestream bench --scenario flood|churn`) end to
end, small: a flooder process sends the largest words messages beside a real-time clip
session and a real-time speech session on a real server. What must hold whatever the
machine's speed: the flood is refused (rate_limited) rather than sent to the inference,
and the healthy sessions get every frame. Their worst gaps are figures for
docs/BENCHMARKS.md, not asserted here (timing on a shared machine)."""

import pytest

from gesturestream.tools.bench.flood import LEAD_S, flood

pytestmark = [pytest.mark.slow, pytest.mark.sockets]  # a server (a model child, a flooder process): ~10 s each


async def test_a_words_flood_is_refused_and_the_healthy_sessions_get_every_frame(tiny_model):
    seconds = 1.5
    result = await flood("words", seconds, tiny_model["model"])
    total_s = seconds + 2 * LEAD_S
    assert result["flood_messages"] > 0 and result["flood_errors"].get("rate_limited", 0) > 0, result
    assert result["clip"]["frames"] == round(total_s * 30) and result["clip"]["dropped"] == 0
    assert result["speech"]["frames"] == int(total_s * 50) * 320 * 30 // 16000 and result["speech"]["errors"] == []
    print(f"worst gaps: clip {result['clip']['worst_gap_s']} s, speech {result['speech']['worst_gap_s']} s")


async def test_the_churn_bench_opens_and_closes_sessions_on_every_transport_and_counts_them():
    """`bench --scenario churn`, small: every session over WebSocket and TCP with TLS (the
    accept gate's own handshake path) runs to its end, and the server's memory and open
    files are sampled from the first session to the last."""
    from gesturestream.tools.bench.churn import churn

    report = await churn(40, tls=True)
    assert report["tls"] and [url.split(":")[0] for url in report["transports"]] == ["wss", "tcps"]
    samples = report["samples"]
    assert samples[0]["sessions"] == 0 and samples[-1]["sessions"] == 40
    assert all(sample["rss_mb"] > 10 and sample["fds"] > 3 for sample in samples)
