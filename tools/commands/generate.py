"""Offline generation: ``gesturestream generate AUDIO.wav --words WORDS.tsv --speaker N -o OUT.bvh``.

Runs the same streaming pipeline a server session runs (models/speech/pipeline.py), fed the
whole file, so for the same seed it gives the same frames as a streamed session.
``--video OUT.mp4`` also renders the motion with the audio muxed in, ``--strip`` a PNG.
"""

from __future__ import annotations

import argparse
import glob
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gesturestream.models.face.model import DEFAULT_FACE_DIR, FaceModel, load_face_model
from gesturestream.models.motion.bvh import BvhMotion, write_bvh
from gesturestream.models.motion.clips import ClipLibrary
from gesturestream.models.motion.frame import MotionFrame
from gesturestream.models.motion.skeleton_map import SkeletonMap, TargetSkeletonError, skeleton_map_for
from gesturestream.models.speech.onnx_model import DEFAULT_MODEL_DIR, ModelLoadError, OnnxGestureModel
from gesturestream.models.speech.pipeline import OFFLINE_CHUNK_S, generate_offline
from gesturestream.models.speech.word_vectors import WordVectors
from gesturestream.models.speech.words import TimedWord
from gesturestream.protocol.target_skeleton import TARGET_SKELETON_PRESETS
from gesturestream.tools.client.run import target_skeleton_option
from gesturestream.tools.client.speech_files import read_speech_file, read_word_file
from gesturestream.tools.errors import CommandError


def generate_frames(
    model: OnnxGestureModel,
    word_vectors: WordVectors,
    samples: np.ndarray,
    sample_rate_hz: int,
    words: tuple[TimedWord, ...] | list[TimedWord] = (),
    speaker: int | None = None,
    seed: int = 0,
    gain: float = 1.0,
    face: FaceModel | None = None,
) -> list[MotionFrame]:
    return generate_offline(model, word_vectors, samples, sample_rate_hz, words, speaker, seed, gain, face)


@dataclass(frozen=True)
class GenerateJob:
    """One clip for ``generate_many``."""

    samples: np.ndarray
    sample_rate_hz: int
    words: tuple[TimedWord, ...] = ()
    speaker: int | None = None
    seed: int = 0
    gain: float = 1.0


def generate_many(model: OnnxGestureModel, word_vectors: WordVectors, jobs: list[GenerateJob]) -> list[list[MotionFrame]]:
    """Several clips at once, as the server runs concurrent sessions: one pipeline each,
    their encoder and decoder steps batched into shared onnxruntime calls
    (``models.speech.batch.BatchRunner``, as the server's scheduler drives it). Each clip gets exactly ``generate_frames``'s
    frames (batched calls are row-wise); what it saves is the per-call cost of steps
    that one clip must make one at a time."""
    from gesturestream.models.speech.batch import (
        AudioChunk,
        BatchRunner,
        BatchSession,
        CollectedMetrics,
        EndOfInput,
        PipelineOptions,
        WordsUpdate,
    )

    frames: list[list[MotionFrame]] = [[] for _ in jobs]
    failures: list[BaseException] = []

    def deliver(session_id: str, work: BatchSession, new: list[MotionFrame]) -> None:
        frames[int(session_id)].extend(new)

    def fail(session_id: str, work: BatchSession, error: BaseException) -> None:
        failures.append(error)

    runner = BatchRunner(model, word_vectors, max(1, len(jobs)), CollectedMetrics(), deliver, fail)
    for index, job in enumerate(jobs):
        options = PipelineOptions(job.speaker, job.seed, job.gain, job.sample_rate_hz, words_wait_s=0.0)
        work = BatchSession(options)
        runner.add(str(index), work)
        work.queue(WordsUpdate(tuple(job.words)))
        chunk = max(1, int(OFFLINE_CHUNK_S * job.sample_rate_hz))
        for start in range(0, len(job.samples), chunk):
            work.queue(AudioChunk(job.samples[start : start + chunk]))
        work.queue(EndOfInput())
    while runner.run_pass() and not failures:
        pass
    if failures:
        raise failures[0]
    return frames


def frames_to_bvh(model: OnnxGestureModel, frames: list[MotionFrame], mapping: SkeletonMap | None = None) -> BvhMotion:
    """The frames as BVH, in the model's skeleton or, with ``mapping``, in its target's."""
    skeleton = model.layout.skeleton
    translations = np.stack([f.translations for f in frames]) if frames else np.zeros((0, skeleton.joint_count, 3))
    rotations = np.stack([f.rotations for f in frames]) if frames else np.zeros((0, skeleton.joint_count, 4))
    if mapping is not None:
        (translations, rotations), skeleton = mapping.frames(translations, rotations), mapping.skeleton
    return BvhMotion.from_transforms(skeleton, 1.0 / model.fps, translations, rotations)


def target_map(model: OnnxGestureModel, target: str | dict[str, Any]) -> SkeletonMap:
    """The model's skeleton onto ``target``, as a session with ``start.target_skeleton``
    maps it (the bundled clips' rest pose is the model's)."""
    try:
        return skeleton_map_for(model.layout.skeleton, ClipLibrary.load(), target)
    except TargetSkeletonError as error:
        raise CommandError(f"--target-skeleton: {error}") from None


def read_speech_float(path: Path, quiet: bool = False) -> tuple[np.ndarray, int]:
    """Any audio file the decoder reads, mono float32, at the rate a live session of the
    same file streams it at (tools/client/speech_files.py), so offline and live agree."""
    audio = read_speech_file(path, quiet=quiet)
    return audio.samples, audio.sample_rate_hz


def load_model(model_dir: Path) -> OnnxGestureModel:
    """The exported model in ``model_dir``, its first-use costs paid (librosa's filterbank
    and its imports, onnxruntime's first runs: ~1.2 s, which the printed "x real time"
    counted as generation before); a folder that holds none is a one-line error."""
    try:
        model = OnnxGestureModel.load(model_dir)
    except ModelLoadError as error:
        raise CommandError(str(error)) from None
    model.warm_up()
    return model


def generate_files(
    audio_paths: list[Path],
    out_dir: Path,
    model_dir: Path,
    speaker: int | None = None,
    seed: int = 0,
    gain: float = 1.0,
    processes: int = 1,
) -> list[tuple[Path, int, float]]:
    """Many WAVs to ``out_dir/<stem>.bvh`` (words from ``<stem>.tsv`` beside each WAV,
    if there is one): process i of N takes files i, i + N, i + 2N, ... and generates
    them as one batch (``generate_many``). Returns (BVH, frames, audio s)."""
    shares = [audio_paths[i::processes] for i in range(processes)]
    shares = [share for share in shares if share]
    arguments = [(share, out_dir, model_dir, speaker, seed, gain) for share in shares]
    if len(shares) <= 1:
        return [row for argument in arguments for row in _generate_share(*argument)]
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(len(shares), mp_context=multiprocessing.get_context("spawn")) as pool:
        results = list(pool.map(_generate_share, *zip(*arguments, strict=True)))
    return [row for rows in results for row in rows]


def _generate_share(
    paths: list[Path], out_dir: Path, model_dir: Path, speaker: int | None, seed: int, gain: float
) -> list[tuple[Path, int, float]]:
    model = load_model(model_dir)
    jobs = []
    for path in paths:
        samples, rate = read_speech_float(path)
        words_path = path.with_suffix(".tsv")
        words = read_word_file(words_path) if words_path.exists() else ()
        jobs.append(GenerateJob(samples, rate, words, speaker, seed, gain))
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = []
    for path, job, frames in zip(paths, jobs, generate_many(model, WordVectors.load(), jobs), strict=True):
        out = out_dir / f"{path.stem}.bvh"
        write_bvh(out, frames_to_bvh(model, frames))
        rows.append((out, len(frames), len(job.samples) / job.sample_rate_hz))
    return rows


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "audio", type=Path, nargs="+",
        help="speech: WAV (any bit depth), FLAC, OGG or MP3, 8-48 kHz (mixed to mono); several: a batch",
    )  # fmt: skip
    parser.add_argument("-o", "--out", type=Path, required=True, help="BVH to write (several files: a directory)")
    parser.add_argument(
        "--words",
        type=Path,
        default=None,
        help="word timings: start<TAB>end<TAB>word per line (seconds); several WAVs: each one's <stem>.tsv beside it",
    )
    parser.add_argument("--speaker", type=int, default=None, help="speaker id; unknown or omitted: neutral style")
    parser.add_argument("--seed", type=int, default=0, help="style sample (the same seed gives the same motion)")
    parser.add_argument("--gain", type=float, default=1.0, help="motion amount, 0..3 (1: as trained)")
    parser.add_argument("--model", type=Path, default=DEFAULT_MODEL_DIR, help="exported model directory")
    parser.add_argument("--processes", type=int, default=1, help="several WAVs: processes sharing them (one per core)")
    parser.add_argument(
        "--curves", type=Path, default=None, help="also the face's ARKit curves, as a Live Link Face CSV (one WAV)"
    )
    parser.add_argument(
        "--face-model", type=Path, default=None, help=f"--curves: face model directory (default {DEFAULT_FACE_DIR})"
    )
    parser.add_argument(
        "--target-skeleton", default=None, metavar="PRESET|FILE",
        help="write the BVH in this skeleton, as a session's start.target_skeleton: a preset "
        f"({', '.join(TARGET_SKELETON_PRESETS)}), a JSON rig or a BVH file's hierarchy (with --target-map) (one WAV)",
    )  # fmt: skip
    parser.add_argument(
        "--target-map", type=Path, default=None, metavar="MAP.json", help="the humanoid map of a --target-skeleton BVH"
    )
    parser.add_argument("--video", type=Path, default=None, help="also render an MP4 with the audio (one WAV)")
    parser.add_argument("--strip", type=Path, default=None, help="also render a PNG strip of frames (one WAV)")


def _expand(paths: list[Path]) -> list[Path]:
    """Paths as given, with shell patterns (a quoted ``takes/*.wav``, or a shell that
    does not expand them) expanded here; a pattern or file that finds nothing is an error."""
    found: list[Path] = []
    for path in paths:
        text = str(path)
        if any(char in text for char in "*?["):
            matches = sorted(Path(p) for p in glob.glob(text))
            if not matches:
                raise CommandError(f"no file matches {text!r}")
            found += matches
        elif not path.is_file():
            raise CommandError(f"no such audio file: {text}")
        else:
            found.append(path)
    return found


def run(args: argparse.Namespace) -> int:
    args.audio = _expand(args.audio)
    if len(args.audio) > 1:
        if args.words or args.video or args.strip or args.curves or args.target_skeleton:
            raise CommandError(
                "with several files, words come from each <stem>.tsv; "
                "--words/--video/--strip/--curves/--target-skeleton take one file"
            )
        if args.processes < 1:
            raise CommandError("--processes must be >= 1")
        started = time.perf_counter()
        rows = generate_files(args.audio, args.out, args.model, args.speaker, args.seed, args.gain, args.processes)
        elapsed = time.perf_counter() - started
        duration = sum(seconds for _, _, seconds in rows)
        print(
            f"{len(rows)} files ({duration:.1f} s of audio) in {elapsed:.2f} s: {duration / elapsed:.0f}x real time -> {args.out}"
        )
        return 0
    (audio,) = args.audio
    samples, rate = read_speech_float(audio)
    words = read_word_file(args.words) if args.words else ()
    model = load_model(args.model)
    face = None
    if args.curves:
        face = load_face_model(args.face_model)
        if face is None:
            raise CommandError(f"--curves needs a face model; none at {DEFAULT_FACE_DIR} (give --face-model DIR)")
    mapping = None  # built before the generation: a rig that cannot be mapped is said at once
    if args.target_skeleton is not None:
        mapping = target_map(model, target_skeleton_option(args.target_skeleton, args.target_map))
    started = time.perf_counter()
    frames = generate_frames(model, WordVectors.load(), samples, rate, words, args.speaker, args.seed, args.gain, face)
    elapsed = time.perf_counter() - started
    motion = frames_to_bvh(model, frames, mapping)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_bvh(args.out, motion)
    duration = len(samples) / rate
    speed = duration / max(elapsed, 1e-9)
    print(f"{len(frames)} frames ({duration:.2f} s of audio) in {elapsed:.2f} s: {speed:.0f}x real time -> {args.out}")
    if args.curves:
        from gesturestream.tools.client.face_csv import write_face_csv

        write_face_csv(args.curves, ((f.time_s, f.curves.tolist()) for f in frames if f.curves is not None), model.fps)
        print(f"face curves -> {args.curves}")
    if args.strip or args.video:
        from gesturestream.tools.commands.render import render_strip, render_video

        if args.strip:
            render_strip(motion, args.strip, title=audio.name)
        if args.video:
            render_video(motion, args.video, audio=audio, title=audio.name)
    return 0
