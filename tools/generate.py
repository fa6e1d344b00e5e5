"""Offline generation: ``gesturestream generate AUDIO.wav --words WORDS.tsv --speaker N -o OUT.bvh``.

Runs the same streaming pipeline a server session runs (models/pipeline.py), fed the
whole file, so for the same seed it gives the same frames as a streamed session.
``--video OUT.mp4`` also renders the motion with the audio muxed in, ``--strip`` a PNG.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from models.bvh import BvhMotion, write_bvh
from models.genea import read_words
from models.onnx_model import DEFAULT_MODEL_DIR, OnnxGestureModel
from models.pipeline import PipelineFrame, SpeechPipeline
from models.word_vectors import WordVectors
from models.words import TimedWord

CHUNK_S = 1.0


def generate_frames(
    model: OnnxGestureModel,
    word_vectors: WordVectors,
    samples: np.ndarray,
    sample_rate_hz: int,
    words: tuple[TimedWord, ...] | list[TimedWord] = (),
    speaker: int | None = None,
    seed: int = 0,
    gain: float = 1.0,
) -> list[PipelineFrame]:
    pipeline = SpeechPipeline(model, word_vectors, speaker=speaker, seed=seed, gain=gain, input_rate_hz=sample_rate_hz)
    pipeline.push_words(words)
    chunk = max(1, int(CHUNK_S * sample_rate_hz))
    frames: list[PipelineFrame] = []
    for start in range(0, len(samples), chunk):
        pipeline.push_audio(samples[start : start + chunk])
        pipeline.run_until_blocked()
        frames.extend(pipeline.take_frames())
    pipeline.finish()
    pipeline.run_until_blocked()
    frames.extend(pipeline.take_frames())
    return frames


def frames_to_bvh(model: OnnxGestureModel, frames: list[PipelineFrame]) -> BvhMotion:
    skeleton = model.layout.skeleton
    translations = np.stack([f.translations for f in frames]) if frames else np.zeros((0, skeleton.joint_count, 3))
    rotations = np.stack([f.rotations for f in frames]) if frames else np.zeros((0, skeleton.joint_count, 4))
    return BvhMotion.from_transforms(skeleton, 1.0 / model.fps, translations, rotations)


def read_wav_float(path: Path) -> tuple[np.ndarray, int]:
    from tools.client import read_wav_pcm16

    pcm, rate = read_wav_pcm16(path)
    return np.frombuffer(pcm, dtype="<i2").astype(np.float32) / 32768.0, rate


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("audio", type=Path, help="16-bit PCM WAV, any sample rate (mixed to mono)")
    parser.add_argument("-o", "--out", type=Path, required=True, help="BVH to write")
    parser.add_argument("--words", type=Path, default=None, help="word timings: start<TAB>end<TAB>word per line (seconds)")
    parser.add_argument("--speaker", type=int, default=None, help="speaker id; unknown or omitted: neutral style")
    parser.add_argument("--seed", type=int, default=0, help="style sample (the same seed gives the same motion)")
    parser.add_argument("--gain", type=float, default=1.0, help="motion amount, 0..3 (1: as trained)")
    parser.add_argument("--model", type=Path, default=DEFAULT_MODEL_DIR, help="exported model directory")
    parser.add_argument("--video", type=Path, default=None, help="also render an MP4 with the audio")
    parser.add_argument("--strip", type=Path, default=None, help="also render a PNG strip of frames")


def run(args: argparse.Namespace) -> int:
    model = OnnxGestureModel.load(args.model)
    samples, rate = read_wav_float(args.audio)
    words = read_words(args.words) if args.words else ()
    started = time.perf_counter()
    frames = generate_frames(model, WordVectors.load(), samples, rate, words, args.speaker, args.seed, args.gain)
    elapsed = time.perf_counter() - started
    motion = frames_to_bvh(model, frames)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_bvh(args.out, motion)
    duration = len(samples) / rate
    speed = duration / max(elapsed, 1e-9)
    print(f"{len(frames)} frames ({duration:.2f} s of audio) in {elapsed:.2f} s: {speed:.0f}x real time -> {args.out}")
    if args.strip or args.video:
        from tools.render import render_strip, render_video

        if args.strip:
            render_strip(motion, args.strip, title=args.audio.name)
        if args.video:
            render_video(motion, args.video, audio=args.audio, title=args.audio.name)
    return 0
