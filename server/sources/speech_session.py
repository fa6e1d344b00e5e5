"""One speech-driven session: client audio and words go to the inference scheduler,
frames come back and go to the send queue. Per-session state only; the model is shared.

Pacing. ``asap``: frames leave as soon as they are made, five at a time (one keyframe
releases the frames up to it), and the writer waits for a slow reader. ``realtime``:
frame n leaves at ``origin + n / fps + delay``, evenly spaced -- origin is the first
audio chunk's arrival (its samples arrived with its last one; so do those of every later
chunk of that size sent at real time), at most ``MAX_CHUNK_ALLOWANCE_S`` after the first
sample's capture; delay the model's largest algorithmic latency plus
``speech_pacing_margin_s`` -- a frame made later than that leaves at once; the oldest
queued frames drop for a slow reader.
"""

from __future__ import annotations

import asyncio
import math
from collections import deque
from collections.abc import Iterable

from gesturestream.models.face.model import ARKIT_CURVES
from gesturestream.models.motion.frame import MotionFrame
from gesturestream.models.speech.batch import EndOfInput, PcmChunk, PipelineFailure, PipelineOptions, StyleChange, WordsUpdate
from gesturestream.models.speech.pipeline import latency_parts_s, samples_needed_for_frame
from gesturestream.protocol.errors import PeerError
from gesturestream.protocol.messages import Audio, ClientMessage, End, ErrorMessage, FrameMessage, Start, Style, Words
from gesturestream.protocol.session import BYTES_PER_SAMPLE, error_message
from gesturestream.server.inference import Scheduler, SpeechWork, words_from_message
from gesturestream.server.sources.base import SourceContext, StreamCore

# A realtime schedule counts from the first chunk's arrival: samples arrive a chunk at a
# time, and counting from the first sample's capture made every frame late by up to a
# chunk (measured: p99 45 ms late with 100 ms chunks, 0 with 20 ms). Capped so a client
# that sends seconds of buffered audio first does not delay its whole session.
MAX_CHUNK_ALLOWANCE_S = 0.5
# Words may come ahead of their audio (a TTS engine knows a sentence's timings first),
# but not unboundedly: a word starting later than this past the audio received so far is
# refused (it would only wait in the timeline).
MAX_WORDS_AHEAD_S = 60.0
# Speech holds 2-4 words a second (6 when fast); a recogniser that revises its words sends
# some again. More than this many per second of audio heard (plus the look-ahead above)
# is no speech: refused, so a flood of words cannot stall the inference (an outside
# probe's 2,000-word messages back to back stalled every speech session 8-9 s).
MAX_WORDS_PER_AUDIO_S = 20
WORDS_LATE_NOTICE_EVERY_S = 1.0  # words_late notices are rate-limited; the metric counts every word


class SpeechSession(StreamCore):
    def __init__(self, session_id: str, start: Start, scheduler: Scheduler, ctx: SourceContext) -> None:
        model, config = scheduler.model, ctx.config
        # Frames come in bursts (one client chunk can make many): the realtime queue holds
        # speech_queue_s of them before it drops the oldest for a slow reader.
        capacity = max(config.send_queue_frames, round(config.speech_queue_s * model.fps))
        # A phone's face (start.face_subject) replaces the speech face: none is computed.
        face = start.speech.face and scheduler.face is not None and start.face_subject is None
        super().__init__(session_id, start, model.fps, model.layout.skeleton, ctx, capacity, ARKIT_CURVES if face else ())
        self.idle_timeout_s: float | None = config.speech_idle_timeout_s
        self.scheduler = scheduler
        speech = start.speech
        self.words_wait_s = config.words_wait_s if speech.words_wait_s is None else speech.words_wait_s
        options = PipelineOptions(
            speech.speaker, speech.seed, speech.gain, speech.sample_rate_hz, self.words_wait_s, speech.audio_format, face
        )
        self._bytes_per_sample = BYTES_PER_SAMPLE[start.speech.audio_format]
        self.work = SpeechWork(options, on_frames=self._on_frames, on_failed=self._on_failed)
        self._failure: BaseException | None = None  # the scheduler's word: the pipeline failed
        self.max_backlog_samples = int(config.max_audio_backlog_s * start.speech.sample_rate_hz)
        self._samples_in = 0
        self._words_in = 0  # words accepted (MAX_WORDS_PER_AUDIO_S)
        self._arrivals: deque[tuple[int, float]] = deque()  # (samples received so far, loop time)
        self._end_time: float | None = None
        self._first_audio_time: float | None = None
        self._frames: deque[MotionFrame] = deque()
        # The largest wait any frame has for its audio, part by part (ready.model says).
        algorithmic = latency_parts_s(model, self.words_wait_s, face)
        self.algorithmic_latency_s = sum(algorithmic.values())
        self.latency_parts_s = {**algorithmic, "compute_margin": config.speech_pacing_margin_s}
        self.pacing_delay_s = sum(self.latency_parts_s.values())  # what ready.model's parts add up to
        self._origin: float | None = None  # loop time the schedule counts from
        self._frames_ready = asyncio.Event()
        self._ended = False
        self._late_words_seen = 0  # counted in the metric
        self._late_words_told = 0  # told to the client
        self._late_notice_at = -math.inf
        # Realtime: how late the latest delivery from inference came (its first frame's
        # arrival minus due time; negative: early); what load shedding looks at. -inf: none
        # yet, or asap.
        self.ready_lateness_s = -math.inf
        self.shed_reason: str | None = None  # set once load shedding ended it

    def model_description(self) -> dict[str, object]:
        model = self.scheduler.model
        return {
            "version": model.version,
            "lookahead_ms": round(1000 * model.lookahead_frames / self.fps, 3),
            "keyframe_interval": model.keyframe_interval,
            "speaker": self.start.speech.speaker,
            "speaker_known": model.knows_speaker(self.start.speech.speaker),
            "speakers": model.speaker_count,
            "seed": self.start.speech.seed,
            "gain": self.start.speech.gain,
            "words_wait_s": self.words_wait_s,
            "algorithmic_latency_ms_max": round(1000 * self.algorithmic_latency_s, 1),
            "realtime_delay_ms": round(1000 * self.pacing_delay_s, 1),
            "latency_parts_ms": {part: round(1000 * seconds, 1) for part, seconds in self.latency_parts_s.items()},
        }

    # ------------------------------------------------------------ input (loop thread)

    def handle(self, message: ClientMessage) -> None:
        if self.shed_reason is not None:
            return  # shed: its error is on the way; nothing more goes to inference
        loop_time = asyncio.get_running_loop().time()
        if isinstance(message, Audio):
            count = len(message.data) // self._bytes_per_sample  # whole samples: the protocol checked
            if self.work.queued_samples + count > self.max_backlog_samples:
                limit_s = self.max_backlog_samples / self.start.speech.sample_rate_hz
                raise PeerError("audio_backlog", f"more than {limit_s:.0f} s of audio waiting; send at most real time")
            self._samples_in += count
            self._arrivals.append((self._samples_in, loop_time))
            if self._first_audio_time is None:
                self._first_audio_time = loop_time
                first_chunk_s = count / self.start.speech.sample_rate_hz
                self._origin = loop_time - first_chunk_s + min(first_chunk_s, MAX_CHUNK_ALLOWANCE_S)
            self.scheduler.submit(self.work, PcmChunk(message.data, count))
        elif isinstance(message, Words):
            heard_s = self._samples_in / self.start.speech.sample_rate_hz
            allowed = int(MAX_WORDS_PER_AUDIO_S * (heard_s + MAX_WORDS_AHEAD_S))
            if self._words_in + len(message.words) > allowed:
                raise PeerError(
                    "rate_limited",
                    f"{len(message.words)} more word(s) refused: {self._words_in} already, and speech holds at most"
                    f" {MAX_WORDS_PER_AUDIO_S} a second of audio ({allowed} for the {heard_s:.1f} s heard and"
                    f" {MAX_WORDS_AHEAD_S:g} s ahead)",
                )
            for index, word in enumerate(message.words):
                if word.start_s > heard_s + MAX_WORDS_AHEAD_S:
                    raise PeerError(
                        "invalid_message",
                        f"words.words[{index}] starts at {word.start_s:g} s, more than {MAX_WORDS_AHEAD_S:g} s"
                        f" after the {heard_s:.3f} s of audio received",
                    )
            self._words_in += len(message.words)
            self.scheduler.submit(self.work, WordsUpdate(tuple(words_from_message(message.words))))
        elif isinstance(message, Style):
            self.scheduler.submit(self.work, StyleChange(message.speaker, message.gain))
        elif isinstance(message, End):
            self._ended = True
            self._end_time = loop_time
            self.scheduler.submit(self.work, EndOfInput())
            self._frames_ready.set()  # with no audio there are no frames to wake produce()

    def _on_frames(self, frames: list[MotionFrame]) -> None:
        self._note_late_words()
        if self.start.pacing == "realtime" and self._origin is not None and frames:
            now = asyncio.get_running_loop().time()
            for frame in frames:
                self.metrics.speech_ready_lateness.add(now - self._due(frame.seq))
            self.ready_lateness_s = now - self._due(frames[0].seq)  # the one that waited longest
        self._frames.extend(frames)
        self._frames_ready.set()

    def _on_failed(self, failure: BaseException) -> None:
        self._failure = failure
        self._frames_ready.set()

    def _note_late_words(self) -> None:
        """Count late words at once; tell the client at most every WORDS_LATE_NOTICE_EVERY_S."""
        if self.work.late_words > self._late_words_seen:
            self.metrics.words_late_total += self.work.late_words - self._late_words_seen
            self._late_words_seen = self.work.late_words
        now = asyncio.get_running_loop().time()
        if self._late_words_seen > self._late_words_told and now - self._late_notice_at >= WORDS_LATE_NOTICE_EVERY_S:
            late = self._late_words_seen - self._late_words_told
            text = (
                f"{late} word(s) arrived after their frames were made and counted for nothing there"
                f" ({self._late_words_seen} in this session); words_wait_s is {self.words_wait_s:g} s:"
                " send words sooner or start with a larger words_wait_s"
            )
            if self.queue.offer_control(ErrorMessage(code="words_late", message=text, fatal=False)):
                self._late_words_told, self._late_notice_at = self._late_words_seen, now

    def _due(self, seq: int) -> float:
        assert self._origin is not None  # frames exist only after audio
        return self._origin + self.pacing_delay_s + seq / self.fps

    # ------------------------------------------------------------ output

    def shed(self, reason: str) -> None:
        """End the session now with a fatal ``server_busy`` (load shedding; frames not yet
        sent are discarded: they are late already)."""
        self.shed_reason = reason
        # Off the inference worker at once, not when the writer has sent the error: a
        # client that reads slowly would otherwise keep costing the load it was shed for.
        self.scheduler.unregister(self.session_id)
        self.queue.put_final(ErrorMessage(code="server_busy", message=reason, fatal=True))

    def _total_frames(self) -> int | None:
        if not self._ended:
            return None
        return int(self._samples_in * self.fps // self.start.speech.sample_rate_hz)

    async def produce(self) -> None:
        self.scheduler.register(self.session_id, self.work)
        try:
            while True:
                total = self._total_frames()
                if total is not None and self.frames_made >= total:
                    break
                await self._frames_ready.wait()
                self._frames_ready.clear()
                if (failure := self._failure) is not None:
                    if not isinstance(failure, PipelineFailure) or failure.code == "internal_error":
                        raise RuntimeError(f"pipeline failed: {failure!r}")  # a bug: logged with its traceback
                    # An event the scheduler logged once for all its sessions: the code, no traceback.
                    self.queue.put_final(error_message(PeerError(failure.code, failure.message)))
                    return
                while self._frames:
                    ready = list(self._frames)
                    self._frames.clear()
                    if self.phone_face is not None:  # framed one by one as they leave: the phone's face then
                        for frame in ready:
                            await self._send(frame, None)
                        continue
                    ready = self.in_target(ready)
                    messages = self.framer.motion_frames(ready)
                    for frame, message in zip(ready, messages, strict=True):
                        await self._send(frame, message)
            self.queue.put_final(self.end_message("client_end"))
        finally:
            self.scheduler.unregister(self.session_id)

    async def _send(self, frame: MotionFrame, message: FrameMessage | None) -> None:
        """One frame out: paced (realtime), to every sink, to the send queue. ``message``
        None: framed here, once it is due, with the phone's face."""
        self.frames_made += 1
        if self.start.pacing == "realtime":
            wait = self._due(frame.seq) - asyncio.get_running_loop().time()
            if wait > 0:
                await asyncio.sleep(wait)
            self.metrics.speech_pacing_lateness.add(max(0.0, -wait))
        if message is None:
            (frame,) = self.in_target([self.with_phone_face(frame)])
            (message,) = self.framer.motion_frames([frame])
        self.outputs.publish(frame)  # every sink, paced as the stream
        if self.start.pacing == "realtime":
            self.queue.offer_frame(message)
        else:
            await self.queue.put_frame(message)

    def _arrival_of(self, sample: int, consume: bool) -> float | None:
        """Loop time at which input sample index ``sample`` had arrived."""
        arrivals = self._arrivals
        while consume and len(arrivals) > 1 and arrivals[0][0] <= sample:
            arrivals.popleft()
        for received, loop_time in arrivals:
            if received > sample:
                return loop_time
        return self._end_time

    def frame_sent(self, message: FrameMessage, now: float) -> None:
        rate = self.start.speech.sample_rate_hz
        model = self.scheduler.model
        instant = int(message.seq * rate / self.fps)
        needed_model = samples_needed_for_frame(model, message.seq, self.words_wait_s, self.work.options.face)
        needed = math.ceil(needed_model * rate / model.audio_config.sample_rate_hz) - 1
        needed_at = self._arrival_of(needed, consume=False)
        arrived = self._arrival_of(instant, consume=True)
        if arrived is not None:
            self.metrics.speech_latency.add(now - arrived)
        if needed_at is not None:
            self.metrics.speech_compute_latency.add(now - needed_at)
        if message.seq == 0 and self._first_audio_time is not None:
            self.metrics.speech_first_frame_latency.add(now - self._first_audio_time)


def speech_sessions_on_worker(sessions: Iterable[object]) -> list[SpeechSession]:
    """The speech sessions the inference worker serves, in admission order: what load
    admission counts and shedding judges. A shed one is off the worker already
    (``SpeechSession.shed``), though it may wait for its writer to send the error."""
    return [session for session in sessions if isinstance(session, SpeechSession) and session.shed_reason is None]
