"""``gesturestream train-face OUT``: synthesise the face's training speech once
(tools/corpus/face_speech.py, cached in ``OUT/face_data.npz``), train the viseme network
(training/face.py) and write ``OUT/face_model.npz`` + ``OUT/face_model.json``; copy both
into ``models/face_model/`` to ship them. Needs the corpus and train extras."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from gesturestream.models.face.model import VISEMES, WINDOW_ROWS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out", type=Path, help="folder for the data cache and the trained face model")
    parser.add_argument("--sentences", type=int, default=2400, help="utterances to synthesise")
    parser.add_argument("--copies", type=int, default=3, help="versions of each: the clean one, then augmented ones")
    parser.add_argument("--epochs", type=int, default=12)
    parser.add_argument("--hidden", type=int, nargs=2, default=(192, 96), metavar=("H1", "H2"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--spectral-mean", action="store_true", help="subtract a running mean spectrum of the speech (models/face/model.py)"
    )
    parser.add_argument(
        "--class-weight-power", type=float, default=0.5, help="loss weight per viseme: (1 / its share) to this power"
    )
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--version", default="face-" + time.strftime("%Y-%m-%d"), help="model version in face_model.json")


def run(args: argparse.Namespace) -> int:
    from gesturestream.tools.corpus.face_speech import synthesise
    from gesturestream.training.face import train

    data = synthesise(args.out, args.sentences, args.copies, args.seed)
    report = train(
        data, args.out, args.epochs, tuple(args.hidden), args.seed, args.threads, args.class_weight_power, args.spectral_mean
    )
    card = {
        "version": args.version,
        "visemes": list(VISEMES),
        "window_rows": WINDOW_ROWS,
        "trained_on": f"up to {args.sentences} sentences, Piper en_US-joe-medium and eSpeak NG voices in turn, x {args.copies}"
        " copies (the first clean, the rest augmented and pitch-shifted)",
        "hidden": list(args.hidden),
        "epochs": args.epochs,
        "spectral_mean": args.spectral_mean,
        "class_weight_power": args.class_weight_power,
        **report,
    }
    (args.out / "face_model.json").write_text(json.dumps(card, indent=1) + "\n", encoding="utf-8")
    print(f"wrote {args.out / 'face_model.npz'} and face_model.json", file=sys.stderr)
    return 0
