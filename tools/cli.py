"""The ``gesturestream`` command: one sub-command per tool (``gesturestream --help``
lists them: serve, client, replay, play-bvh, bench, render, build-corpus, features,
train, evaluate, generate, asr-words, track). A user's mistake is one line on stderr
and exit code 2 (tools/errors.py), never a traceback."""

from __future__ import annotations

import argparse
import errno
import sys
from collections.abc import Sequence

from gesturestream.tools.errors import CommandError


class HelpWithDefaults(argparse.HelpFormatter):
    """Each option's help says its default, where it has a telling one (not None or a
    switch's False) and the text does not already say it."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if (
            action.option_strings
            and default not in (None, False, argparse.SUPPRESS)
            and "default" not in text
            and not isinstance(action, argparse._HelpAction | argparse._VersionAction)
        ):
            text += " (default: %(default)s)"
        return text


def package_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("gesturestream")
    except PackageNotFoundError:  # run from a tree that was never installed
        return "unknown"


# Where a user goes next from the help of the commands that feed engines and apps.
EPILOGS = {
    "serve": "Set-up guides for Unreal (Live Link), Unity, VTuber apps (VMC), Blender and the web: docs/ENGINES.md",
}


def build_parser() -> argparse.ArgumentParser:
    from gesturestream.server import cli as serve_cli
    from gesturestream.tools.bench import command as bench
    from gesturestream.tools.client import run as client
    from gesturestream.tools.commands import (
        asr_words,
        evaluate,
        features,
        generate,
        play_bvh,
        render,
        replay,
        track,
        train_face,
    )
    from gesturestream.tools.corpus import build as build_corpus
    from gesturestream.training import cli as train_cli

    parser = argparse.ArgumentParser(
        prog="gesturestream",
        description="speech / motion capture to streamed skeletal animation",
        epilog=EPILOGS["serve"],
    )
    parser.add_argument("--version", action="version", version=f"gesturestream {package_version()}")
    commands = parser.add_subparsers(dest="command", required=True)
    for name, module, text in (
        ("serve", serve_cli, "run the streaming server"),
        ("client", client, "stream to a server; save BVH, a recording and latency figures"),
        ("replay", replay, "re-send a recording and compare, or play its frames to a consumer"),
        ("play-bvh", play_bvh, "stream a BVH file to UDP JSONLiveLink or WebSocket watchers"),
        ("bench", bench, "measure latency, capacity and memory of real-time sessions"),
        ("render", render, "draw a BVH as a strip of stick-figure frames (PNG)"),
        ("build-corpus", build_corpus, "build the demo corpus: real capture composed onto synthetic speech"),
        ("features", features, "build the training feature store from a corpus in the GENEA 2022 layout"),
        ("train", train_cli, "train the gesture model on a feature store (needs the train extra: torch)"),
        (
            "train-face",
            train_face,
            "train the face's viseme network on synthetic speech with known phones (train + corpus extras)",
        ),
        ("evaluate", evaluate, "chapter 5.6 metrics of an exported model and baselines on held-out takes"),
        ("generate", generate, "speech (WAV + word timings) to a BVH, offline, with the streaming pipeline"),
        ("asr-words", asr_words, "word timings from a real recogniser (PocketSphinx), <stem>.tsv beside each audio file"),
        ("track", track, "a person in video (file or camera) drives the skeleton: MediaPipe landmarks, retargeted"),
    ):
        epilog = EPILOGS.get(name)
        sub = commands.add_parser(name, help=text, description=text, epilog=epilog, formatter_class=HelpWithDefaults)
        module.add_arguments(sub)
        for action in sub._actions:  # argparse shows no help line at all for an option without help
            if action.help is None and action.option_strings and action.default not in (None, False):
                action.help = "default: %(default)s"
        sub.set_defaults(run=module.run)
    return parser


# Optional extras by the module they bring: a command that needs one says which to install.
EXTRA_FOR_MODULE = {
    "matplotlib": "render",
    "imageio_ffmpeg": "render",
    "torch": "train",
    "onnx": "train",
    "piper": "corpus",
    "espeakng_loader": "corpus",
    "chatterbot_corpus": "corpus",
    "yaml": "corpus",
    "sentence_transformers": "wordvectors",
    "pocketsphinx": "asr",
    "audiomentations": "train",
    "mediapipe": "video",
    "cv2": "video",
    "skimage": "video",
}


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.run(args))
    except CommandError as error:
        print(f"gesturestream {args.command}: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except ModuleNotFoundError as error:
        top = (error.name or "").split(".")[0]
        if top not in EXTRA_FOR_MODULE:
            raise
        extra = EXTRA_FOR_MODULE[top]
        print(
            f"gesturestream {args.command}: needs {top!r}, from the {extra!r} extra: pip install 'gesturestream[{extra}]'"
            f" (in a clone: .venv/bin/pip install -e '.[{extra}]')",
            file=sys.stderr,
        )
        return 2
    except OSError as error:
        if error.errno != errno.EADDRINUSE:
            raise
        print(
            f"gesturestream {args.command}: {error.strerror}: another program (another gesturestream serve?) holds the"
            " port; stop it or pick others with --ws-port/--tcp-port (0: any free port)",
            file=sys.stderr,
        )
        return 2


if __name__ == "__main__":
    sys.exit(main())
