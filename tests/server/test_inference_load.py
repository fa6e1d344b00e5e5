"""Load admission (tier 1: the arithmetic of admission.InferenceLoad; tier 2: a real
server refusing a speech session with server_busy while it keeps serving the others)."""

import asyncio
import json

import pytest
import websockets

from gesturestream.server.admission import InferenceLoad, sessions_to_shed
from gesturestream.server.app import GestureServer
from gesturestream.server.config import ServerConfig
from tests.conftest import http_get, inference_ready, scaled

SPEECH_START = {"type": "start", "version": 1, "source": "speech", "words_wait_s": 0.0}


@pytest.mark.unit
def test_share_is_busy_time_over_wall_time_within_the_window() -> None:
    load = InferenceLoad(window_s=2.0)
    assert load.share is None and load.per_session is None and load.expected_share(5) is None
    load.add(10.0, 0.0, 0.0, 4)
    load.add(10.5, 0.1, 2.0, 4)  # 20 % busy over the first half second
    assert load.share == pytest.approx(0.2)
    for step in range(1, 9):  # then 60 % busy for 4 s: the first interval leaves the window
        load.add(10.5 + 0.5 * step, 0.1 + 0.3 * step, 2.0 + 2.0 * step, 4)
    assert load.share == pytest.approx(0.6)


@pytest.mark.unit
def test_a_session_costs_busy_time_per_second_of_audio() -> None:
    load = InferenceLoad(window_s=10.0)
    load.add(0.0, 0.0, 0.0, 0)
    load.add(1.0, 0.01, 0.0, 0)  # idle: no cost measured from it
    assert load.per_session is None and load.expected_share(3) is None
    load.add(2.0, 0.31, 10.0, 10)  # 10 real-time sessions for a second
    assert load.per_session == pytest.approx(0.31 / 10)  # the window's busy time, idle rounds included
    load.add(3.0, 1.11, 30.0, 20)
    assert load.per_session == pytest.approx(1.11 / 30)
    assert load.expected_share(20) == pytest.approx(20 * 1.11 / 30)


@pytest.mark.unit
def test_a_session_sending_faster_than_real_time_costs_its_audio_not_the_busy_worker() -> None:
    load = InferenceLoad()
    load.add(0.0, 0.0, 0.0, 1)
    load.add(0.5, 0.49, 12.0, 1)  # one asap session: the worker 98 % busy on 12 s of audio
    assert load.share == pytest.approx(0.98)
    assert load.expected_share(2) == pytest.approx(2 * 0.49 / 12)  # room for real-time sessions


@pytest.mark.unit
def test_the_last_cost_stands_through_a_quiet_spell_and_a_new_worker_starts_afresh() -> None:
    load = InferenceLoad(window_s=1.0)
    load.add(0.0, 0.0, 0.0, 8)
    load.add(0.5, 0.2, 4.0, 8)  # 5 % a session
    for step in range(1, 6):  # sessions all gone: idle readings
        load.add(0.5 + 0.5 * step, 0.2, 4.0, 0)
    assert load.share == pytest.approx(0.0)
    assert load.per_session == pytest.approx(0.05)
    assert load.expected_share(4) == pytest.approx(0.2)  # judged by the cost last measured
    load.add(0.1, 0.0, 0.0, 0)  # a restarted worker: its clock and totals begin again
    assert load.share is None
    load.add(0.6, 0.1, 1.0, 2)
    assert load.share == pytest.approx(0.2) and load.per_session == pytest.approx(0.1)


@pytest.mark.unit
def test_a_cost_speaks_for_twice_the_sessions_it_was_measured_with() -> None:
    load = InferenceLoad()
    assert load.trusted_sessions == InferenceLoad.BLIND_SESSIONS  # nothing measured yet
    load.add(0.0, 0.0, 0.0, 0)
    load.add(0.5, 0.1, 0.0, 12)  # sessions, but no audio taken in yet: nothing measured
    assert load.trusted_sessions == InferenceLoad.BLIND_SESSIONS
    load.add(1.0, 0.2, 6.0, 12)
    assert load.trusted_sessions == 24
    load.add(1.5, 0.3, 12.0, 3)  # sessions ended: the figure speaks for fewer
    assert load.trusted_sessions == InferenceLoad.BLIND_SESSIONS


@pytest.mark.unit
def test_shedding_ends_the_newest_sessions_past_the_limit_only_when_frames_are_late() -> None:
    cost = 0.125  # each session 12.5 % of the worker (binary fractions: exact sums)

    def expected(n: int) -> float:
        return n * cost

    on_time, late = [-0.05] * 10, [-0.05] * 9 + [1.5]
    assert sessions_to_shed(on_time, expected, 0.75, 1.0) == 0  # over the limit, but on time: nothing
    assert sessions_to_shed(late, expected, 0.75, 1.0) == 4  # 6 fit under 75 %
    assert sessions_to_shed(late, expected, 0.75, 2.0) == 0  # not late enough
    assert sessions_to_shed(late[:5], expected, 0.75, 1.0) == 0  # 5 fit
    assert sessions_to_shed([2.0, 2.0], lambda n: 5.0 * n, 0.7, 1.0) == 1  # never the last one
    assert sessions_to_shed(late, lambda n: None, 0.7, 1.0) == 0  # nothing measured: nothing to go by
    assert sessions_to_shed([], expected, 0.7, 1.0) == 0


# ------------------------------------------------------------------ tier 2: real sockets


async def _stream(ws, seconds: float, chunk_s: float = 0.02, others: list | None = None) -> int:
    """Sends ``seconds`` of quiet noise at real time; returns the frames received meanwhile
    (the other messages go to ``others``)."""
    import numpy as np

    rng = np.random.default_rng(0)
    frames = 0
    chunk = (0.01 * rng.standard_normal(int(16000 * chunk_s)) * 32767).astype("<i2").tobytes()
    loop = asyncio.get_running_loop()
    began = loop.time()
    sent = 0
    while sent * chunk_s < seconds:
        await ws.send(chunk)
        sent += 1
        try:
            while True:
                message = await asyncio.wait_for(ws.recv(), max(0.0, began + sent * chunk_s - loop.time()))
                if isinstance(message, str) and message.startswith('{"type":"frame"'):
                    frames += 1
                elif others is not None:
                    others.append(json.loads(message))
        except TimeoutError:
            pass
    return frames


@pytest.mark.sockets
@pytest.mark.parametrize("inference", ["thread", "process"])
@pytest.mark.slow
async def test_a_speech_start_is_refused_with_server_busy_when_the_load_would_pass_the_limit(onnx_model, inference) -> None:
    # A limit no second session fits under: one session's measured cost is far above it.
    config = ServerConfig(ws_port=0, tcp_port=None, inference=inference, max_inference_load=1e-6, admission_wait_s=0.5)
    server = GestureServer(config, model=onnx_model)
    await server.start()
    try:
        url = f"ws://127.0.0.1:{server.ws_port}/"
        await inference_ready(server)  # the child loads the model in the background
        async with websockets.connect(url) as first:
            # The first is admitted: nothing is measured yet.
            await first.send(json.dumps({**SPEECH_START, "pacing": "asap"}))
            assert json.loads(await first.recv())["type"] == "ready"
            frames_before = await _stream(first, scaled(1.5))  # readings with a session come every 0.5 s
            metrics = await http_get(server.ws_port, "/metrics")
            assert "gesturestream_inference_session_share" in metrics
            health = json.loads((await http_get(server.ws_port, "/healthz")).split("\r\n\r\n", 1)[1])
            assert 0 < health["inference_busy_share"] <= 1 and health["speech_session_share"] > 0
            async with websockets.connect(url) as second:
                await second.send(json.dumps(SPEECH_START))
                refusal = json.loads(await second.recv())
                assert (refusal["type"], refusal["code"], refusal["fatal"]) == ("error", "server_busy", True)
                assert "limit" in refusal["message"] and "2 speech sessions" in refusal["message"]
                with pytest.raises(websockets.ConnectionClosed):
                    await asyncio.wait_for(second.recv(), scaled(5))
            # A clip session is not the inference's load: admitted.
            async with websockets.connect(url) as clip:
                await clip.send(json.dumps({"type": "start", "version": 1, "source": "clip", "duration_s": 0.2}))
                assert json.loads(await clip.recv())["type"] == "ready"
            # The admitted session goes on as before.
            frames_after = await _stream(first, scaled(1.0))
            assert frames_before > 0 and frames_after > 0
        metrics = await http_get(server.ws_port, "/metrics")
        assert 'gesturestream_errors_total{code="server_busy"} 1' in metrics
        assert "gesturestream_sessions_refused_total 1" in metrics
    finally:
        await server.stop()


@pytest.mark.sockets
async def test_without_a_load_limit_the_second_session_is_admitted(onnx_model) -> None:
    config = ServerConfig(ws_port=0, tcp_port=None, inference="thread", max_inference_load=None)
    server = GestureServer(config, model=onnx_model)
    await server.start()
    try:
        url = f"ws://127.0.0.1:{server.ws_port}/"
        async with websockets.connect(url) as first:
            await first.send(json.dumps({**SPEECH_START, "pacing": "asap"}))
            assert json.loads(await first.recv())["type"] == "ready"
            await _stream(first, scaled(1.5))
            assert server.scheduler is not None and server.scheduler.expected_load(2) is not None
            async with websockets.connect(url) as second:
                await second.send(json.dumps(SPEECH_START))
                assert json.loads(await second.recv())["type"] == "ready"
    finally:
        await server.stop()


@pytest.mark.sockets
async def test_a_burst_of_speech_starts_is_let_in_as_load_readings_come(onnx_model) -> None:
    """Twelve starts at once on a fresh server: the first InferenceLoad.BLIND_SESSIONS
    are admitted at once, the rest wait for a reading with sessions (none refused)."""
    config = ServerConfig(ws_port=0, tcp_port=None, inference="thread", max_inference_load=10.0, admission_wait_s=scaled(20))
    server = GestureServer(config, model=onnx_model)
    await server.start()
    try:
        url = f"ws://127.0.0.1:{server.ws_port}/"

        async def client() -> float:
            async with websockets.connect(url) as ws:
                loop = asyncio.get_running_loop()
                asked = loop.time()
                await ws.send(json.dumps({**SPEECH_START, "pacing": "asap"}))
                reply = json.loads(await asyncio.wait_for(ws.recv(), scaled(30)))
                assert reply["type"] == "ready", reply
                waited = loop.time() - asked
                await _stream(ws, 2.0)
                return waited

        waits = await asyncio.gather(*(client() for _ in range(12)))
        assert sum(wait >= 0.25 for wait in waits) >= 12 - InferenceLoad.BLIND_SESSIONS
        assert sum(wait < 0.25 for wait in waits) >= 1
    finally:
        await server.stop()


@pytest.mark.sockets
@pytest.mark.slow
async def test_when_frames_fall_behind_the_newest_speech_session_is_shed_and_the_other_goes_on(onnx_model) -> None:
    """A limit no two sessions fit under, frames due with no compute margin while passes
    run only every 0.2 s (so frames come late) and a shedding threshold of 0: of two sessions admitted
    together (before anything was measured), the newer ends with server_busy and the
    older keeps streaming."""
    config = ServerConfig(
        ws_port=0,
        tcp_port=None,
        inference="thread",
        max_inference_load=1e-6,
        shed_late_s=0.0,
        speech_pacing_margin_s=0.0,
        inference_pass_interval_s=0.2,
        admission_wait_s=0.0,
    )
    server = GestureServer(config, model=onnx_model)
    await server.start()
    try:
        url = f"ws://127.0.0.1:{server.ws_port}/"

        async def session(name: str) -> tuple[str, int, dict]:
            async with websockets.connect(url) as ws:
                await ws.send(json.dumps({**SPEECH_START, "subject": name}))
                assert json.loads(await ws.recv())["type"] == "ready"
                frames, others = 0, []
                try:
                    frames = await _stream(ws, scaled(4.0), others=others)
                    await ws.send(json.dumps({"type": "end"}))
                    while (message := json.loads(await asyncio.wait_for(ws.recv(), scaled(10))))["type"] == "frame":
                        frames += 1
                except websockets.ConnectionClosed:
                    message = others[-1] if others else {"type": "closed"}
                return name, frames, message

        first, second = await asyncio.gather(session("older"), session("newer"))
        outcomes = {name: last for name, _, last in (first, second)}
        shed = [name for name, last in outcomes.items() if last.get("code") == "server_busy"]
        assert len(shed) == 1, outcomes
        assert outcomes[shed[0]]["fatal"] and "fell" in outcomes[shed[0]]["message"]
        kept = next(result for result in (first, second) if result[0] not in shed)
        assert kept[2]["type"] == "end" and kept[1] > 60, kept  # streamed on to its end
        assert server.metrics.sessions_shed_total == 1
    finally:
        await server.stop()


@pytest.mark.sockets
@pytest.mark.parametrize("inference", ["thread", "process"])
@pytest.mark.slow
async def test_a_shed_session_leaves_the_inference_worker_at_once_and_takes_no_more_input(onnx_model, inference) -> None:
    """Shedding takes the session off the worker when it is judged, not when its client
    has read the error (a slow reader would keep costing the load it was shed for); audio
    it sends meanwhile goes nowhere, and admission no longer counts it."""
    from gesturestream.protocol.messages import Audio
    from gesturestream.server.sources.speech_session import SpeechSession

    # A limit no second session fits under: a shed session still counted would refuse the next.
    config = ServerConfig(ws_port=0, tcp_port=None, inference=inference, max_inference_load=1e-6, shed_late_s=None)
    server = GestureServer(config, model=onnx_model)
    await server.start()
    try:
        await inference_ready(server)
        async with websockets.connect(f"ws://127.0.0.1:{server.ws_port}/") as ws:
            await ws.send(json.dumps(SPEECH_START))
            assert json.loads(await ws.recv())["type"] == "ready"
            assert await _stream(ws, scaled(1.0)) > 0
            (session,) = server.sessions.values()
            assert isinstance(session, SpeechSession) and server.scheduler is not None
            assert server.scheduler.sessions == 1
            speech = server.sources["speech"]
            assert speech.unavailable() is not None  # measured by now: a second would not fit
            queued = session.work.queued_samples
            session.shed("fell behind (test)")
            assert server.scheduler.sessions == 0  # in the same step, before any send
            session.handle(Audio(b"\x00\x00" * 320))
            assert session.work.queued_samples == queued
            assert speech.unavailable() is None  # the shed one is not counted as live
            others: list = []
            with pytest.raises(websockets.ConnectionClosed):
                while True:
                    message = await asyncio.wait_for(ws.recv(), scaled(5))
                    if not message.startswith('{"type":"frame"'):
                        others.append(json.loads(message))
            assert [(m["type"], m["code"], m["fatal"]) for m in others] == [("error", "server_busy", True)]
    finally:
        await server.stop()
