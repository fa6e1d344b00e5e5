"""``gesturestream asr-words AUDIO...``: word timings from a real recogniser, as a live
ASR would give them, written as ``<stem>.tsv`` beside each file (GENEA's
``start<TAB>end<TAB>word``): what ``gesturestream generate --words`` and the evaluation's
real-speech check read. PocketSphinx (BSD, its English model inside the wheel; the
optional ``asr`` extra) decodes 16 kHz audio offline; its words are noisy, like a live
recogniser's."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

FRAMES_PER_S = 100  # PocketSphinx's feature frame rate
NOT_WORDS = {"<s>", "</s>", "<sil>", "[noise]", "[laughter]", "[cough]"}


def recognise(samples: np.ndarray, rate: int = 16000) -> list[tuple[float, float, str]]:
    """(start_s, end_s, word) for each recognised word of mono float ``samples`` at 16 kHz."""
    from pocketsphinx import Decoder

    if rate != 16000:
        raise ValueError("recognise takes 16 kHz audio")
    decoder = Decoder(samprate=rate, loglevel="FATAL")
    pcm = (np.clip(samples, -1, 1) * 32767).astype("<i2").tobytes()
    decoder.start_utt()
    decoder.process_raw(pcm, full_utt=True)
    decoder.end_utt()
    words = []
    for segment in decoder.seg():
        word = segment.word.split("(")[0].lower()  # "read(2)": an alternate pronunciation
        if word in NOT_WORDS or word.startswith("+"):
            continue
        words.append((segment.start_frame / FRAMES_PER_S, (segment.end_frame + 1) / FRAMES_PER_S, word))
    return words


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "audio", type=Path, nargs="+", help="audio files (anything librosa reads); <stem>.tsv is written beside each"
    )
    parser.add_argument("--force", action="store_true", help="overwrite TSVs that exist")


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from gesturestream.models.dataset.genea import read_audio

    for path in tqdm(args.audio, desc="recognising", unit="file"):
        out = path.with_suffix(".tsv")
        if out.exists() and not args.force:
            print(f"asr-words: {out} exists (--force to overwrite)")
            continue
        words = recognise(read_audio(path, 16000))
        out.write_text("".join(f"{start:.2f}\t{end:.2f}\t{word}\n" for start, end, word in words))
        print(f"asr-words: {len(words)} words -> {out}")
    return 0
