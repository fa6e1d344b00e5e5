"""Everyday mistakes on the command line (issue 31): each is run as a user runs it, in
its own process, and must exit 2 with one line that says what is wrong and what to do,
no traceback. Also: conflicting options are refused, `--version`, help with defaults."""

import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gesturestream.tools.client.run import write_wav_pcm16
from tests.conftest import FIXTURES
from tests.product.test_first_hour import _command, _one_clear_line

pytestmark = pytest.mark.system  # each mistake in its own process

ROOT = Path(__file__).resolve().parents[2]
CLIP = str(ROOT / "models" / "clips" / "bye.bvh")


def _closed_port() -> int:
    """A port nothing listens on (bound, then let go)."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, str]:
    folder = tmp_path_factory.mktemp("mistakes")
    (folder / "notes.txt").write_text("these are my notes\n")
    (folder / "bad.tsv").write_text("0.1\tsoon\thello\n")
    (folder / "short.tsv").write_text("0.1 0.4 hello\n")  # spaces, not tabs
    write_wav_pcm16(folder / "speech.wav", np.zeros(16000, np.float32), 16000)
    (folder / "notes.jsonl").write_text('{"format": "something-else"}\n')
    return {path.name: str(path) for path in folder.iterdir()} | {"missing": str(folder / "missing")}


MISTAKES = {
    # what the user typed ({placeholders} filled from `files`), then words the one line must hold
    "client, a missing audio file": ("client --wav {missing}.wav", ["no such audio file"]),
    "client, a text file as audio": ("client --wav {notes.txt}", ["cannot read it as audio", "readable: WAV"]),
    "client, no server running": ("client --play bye --url ws://127.0.0.1:{port}/", ["cannot connect", "gesturestream serve"]),
    "client, no server on tcp": ("client --play bye --url tcp://127.0.0.1:{port}", ["cannot connect"]),
    "client, an http:// address": ("client --play bye --url http://127.0.0.1:8765/", ["not a server address", "ws://"]),
    "client, a missing words file": ("client --wav {speech.wav} --words {missing}.tsv", ["no such words file"]),
    "client, malformed words": ("client --wav {speech.wav} --words {bad.tsv}", ["bad time", "start<TAB>end<TAB>word"]),
    "client, words without tabs": ("client --wav {speech.wav} --words {short.tsv}", ["expected start<TAB>end<TAB>word"]),
    "client, --wav and --play": ("client --wav {speech.wav} --play bye", ["--wav and --play", "one"]),
    "client, --words without --wav": ("client --play bye --words {bad.tsv}", ["--words goes with --wav"]),
    "client, --loop without --play": ("client --wav {speech.wav} --loop", ["--loop"]),
    "client, nothing to stream": ("client", ["give --wav"]),
    "generate, a missing words file": ("generate {speech.wav} --words {missing}.tsv -o {missing}.bvh", ["no such words file"]),
    "generate, malformed words": ("generate {speech.wav} --words {bad.tsv} -o {missing}.bvh", ["bad time"]),
    "generate, a text file as audio": ("generate {notes.txt} -o {missing}.bvh", ["cannot read it as audio"]),
    "generate, a missing model": ("generate {speech.wav} -o {missing}.bvh --model /nonexistent", ["missing"]),
    "replay, a missing recording": ("replay {missing}.jsonl --udp 127.0.0.1:9", ["no such recording", "--record"]),
    "replay, not a recording": ("replay {notes.txt} --udp 127.0.0.1:9", ["not a session recording"]),
    "replay, another JSON file": ("replay {notes.jsonl} --udp 127.0.0.1:9", ["not a session recording"]),
    "replay, nowhere to play": ("replay {notes.jsonl}", ["give --url"]),
    "render, a missing BVH": ("render {missing}.bvh -o {missing}.png", ["no such BVH file"]),
    "render, not a BVH": ("render {notes.txt} -o {missing}.png", ["not a BVH file"]),
    "render, a WAV as BVH": ("render {speech.wav} -o {missing}.png", ["not a BVH file"]),
    "render, no output": ("render {clip}", ["give -o"]),
    "render, --audio without --video": ("render {clip} -o {missing}.png --audio {speech.wav}", ["--audio goes under a --video"]),
    "play-bvh, a missing BVH": ("play-bvh {missing}.bvh --udp 127.0.0.1:9", ["no such BVH file"]),
    "play-bvh, not a BVH": ("play-bvh {notes.txt} --udp 127.0.0.1:9", ["not a BVH file"]),
    "play-bvh, nowhere to play": ("play-bvh {clip}", ["give --udp"]),
    "serve, a missing clip folder": ("serve --clips /nonexistent {ports}", ["--clips", "no such folder"]),
    "serve, a folder without clips": ("serve --clips {folder} {ports}", ["no .bvh clips"]),
    "serve, a missing model": ("serve --model /nonexistent {ports}", ["--model", "no such folder"]),
    "serve, a folder without a model": ("serve --model {folder} {ports}", ["--model", "missing"]),
    "serve, a missing token file": ("serve --token-file {missing} {ports}", ["--token-file"]),
    "serve, a missing certificate": ("serve --tls-cert {missing} --tls-key {missing} --ws-port 0", ["--tls-cert"]),
    "serve, an unknown rest clip": ("serve --rest-clip nope --no-speech {ports}", ["--rest-clip nope"]),
    "track, a missing video": ("track {missing}.mp4 --bvh {missing}.bvh", ["no such video file"]),
    "track, no output": ("track {speech.wav}", ["no output"]),
    "track, an http:// address": ("track --camera 0 --url http://127.0.0.1/", ["not a server address"]),
}


@pytest.mark.parametrize("mistake", list(MISTAKES))
def test_an_everyday_mistake_is_one_line_and_exit_2(mistake, files):
    argv, needles = MISTAKES[mistake]
    places = {f"{{{name}}}": path for name, path in files.items()} | {"{clip}": CLIP, "{ports}": "--ws-port 0 --tcp-port off"}
    places |= {"{port}": str(_closed_port()), "{folder}": str(Path(files["missing"]).parent)}
    for place, value in places.items():
        argv = argv.replace(place, value)
    _one_clear_line(_command(*argv.split()), *needles)


def test_track_with_no_server_running_says_so(tmp_path):
    pytest.importorskip("cv2")
    pytest.importorskip("skimage")
    from gesturestream.tools.commands.track import astronaut_video

    video = astronaut_video(tmp_path / "a.mp4", frames=5)
    result = _command("track", str(video), "--url", f"ws://127.0.0.1:{_closed_port()}/")
    _one_clear_line(result, "cannot connect", "gesturestream serve")


def test_version_and_help_that_shows_defaults():
    result = subprocess.run(
        [sys.executable, "-m", "gesturestream.tools.cli", "--version"], capture_output=True, text=True, cwd=ROOT, check=True
    )
    assert result.stdout.strip() == "gesturestream 0.1.0"
    help_text = subprocess.run(
        [sys.executable, "-m", "gesturestream.tools.cli", "serve", "--help"], capture_output=True, text=True, cwd=ROOT, check=True
    ).stdout
    flat = " ".join(help_text.split())
    for shown in ("(default: 8765)", "(default: 8766)", "default: 64", "default: INFO", "(default: 30.0)", "(default: 60.0)"):
        assert shown in flat, shown


def test_a_words_file_that_exists_counts(tmp_path):
    """The other side of 'a missing --words file is an error': a present one changes the motion."""
    speech, words = FIXTURES / "speech_hello.wav", FIXTURES / "speech_hello.tsv"
    plain, worded = tmp_path / "plain.bvh", tmp_path / "words.bvh"
    assert _command("generate", str(speech), "-o", str(plain)).returncode == 0
    assert _command("generate", str(speech), "--words", str(words), "-o", str(worded)).returncode == 0
    assert plain.read_bytes() != worded.read_bytes()
