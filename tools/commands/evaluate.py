"""``gesturestream evaluate``: the body's metrics (training/evaluate.py: held-out takes
of a feature store, ``--real-speech DIR``) and, with ``--face``, the face's
(tools/commands/face_metrics.py: on ``--real-speech``'s files and on held-out voices), written to
``OUT/face_report.json`` beside the body's ``OUT/report.json``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from gesturestream.training import evaluate as body


def add_arguments(parser: argparse.ArgumentParser) -> None:
    body.add_arguments(parser)
    parser.add_argument(
        "--face",
        action="store_true",
        help="also the face's figures: on --real-speech's files (phones aligned to <stem>.words.txt, else to the"
        " recogniser's words) and on held-out eSpeak NG voices reading IEEE sentences (the asr and corpus extras)",
    )
    parser.add_argument("--face-model", type=Path, default=None, help="--face: face model directory (default: the bundled one)")


def face_report(face_dir: Path | None, real_speech: Path | None) -> dict[str, Any]:
    from gesturestream.models.face.model import load_face_model
    from gesturestream.tools.commands.face_metrics import face_table, held_out_voice_face, real_speech_face
    from gesturestream.tools.errors import CommandError

    face = load_face_model(face_dir)
    if face is None:
        raise CommandError("evaluate --face: no face model bundled (give --face-model DIR)")
    report: dict[str, Any] = {"face_model": face.version}
    columns = {}
    if real_speech is not None:
        report["real_speech"] = real_speech_face(face, real_speech)
        columns[f"real speech ({real_speech.name})"] = report["real_speech"]["summary"]
    report["held_out_voices"] = held_out_voice_face(face)
    for voice, figures in report["held_out_voices"]["voices"].items():
        columns[f"eSpeak {voice}"] = figures
    report["table_markdown"] = face_table(columns)
    return report


def run(args: argparse.Namespace) -> int:
    if args.face:
        report = face_report(args.face_model, args.real_speech)
        print(report["table_markdown"])
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "face_report.json").write_text(json.dumps(report, indent=2) + "\n")
        if args.store is None and args.real_speech is None:
            return 0
    return body.run(args)
