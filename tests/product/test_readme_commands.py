"""The README's "Use it" commands, as written (issue 31). Every `gesturestream` line of
the section's shell blocks is in COMMANDS below (a line added to the README without a
row here fails the first test), and each is either run here or, where it cannot run on
a build machine, parsed by the real command-line parser with the reason said.

Run as written, in a scratch folder holding the files the README names: `speech.wav`
and `speech.tsv` (the first 4 s of the shipped fixture, as the README says to copy
it), `takes/*.wav`, `talk.mp4` (a test video), `models/clips/` (the clone's). What
differs from a user's terminal: the server is one this test started on a free port, so
`ws://127.0.0.1:8765/` becomes its address (and a client line that relies on the
default gets it as --url); UDP and VMC targets are this test's sockets; a microphone is
a file of raw PCM; a line that runs until stopped (--loop, serve) is stopped once what
it sends has been checked."""

import json
import os
import re
import shlex
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import soundfile

from gesturestream.models.motion.bvh import read_bvh
from gesturestream.protocol.formats import CURVE_DECIMALS
from gesturestream.tools.cli import build_parser
from tests.conftest import FIXTURES, scaled
from tests.server.test_udp_and_tools import parse_like_jsonlivelink

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent  # where `gesturestream` is installed beside this interpreter

pytestmark = pytest.mark.system

RUN, PARSE = "run", "parse"
COMMANDS = {
    "gesturestream client --wav speech.wav --words speech.tsv --speaker 3 --bvh out.bvh --record session.jsonl": RUN,
    "arecord -q -f S16_LE -r 16000 -c 1 -t raw | gesturestream client --pcm-stdin 16000 --speaker 0": RUN,
    "gesturestream render out.bvh -o strip.png --video out.mp4 --audio speech.wav": RUN,
    "gesturestream generate speech.wav --words speech.tsv --speaker 3 -o offline.bvh --video offline.mp4": RUN,
    "gesturestream generate takes/*.wav --speaker 3 -o generated/ --processes 2": RUN,
    "gesturestream client --play wave_right_hand --play bow --bvh out.bvh --record session.jsonl": RUN,
    "gesturestream replay session.jsonl --url ws://127.0.0.1:8765/": RUN,
    "gesturestream replay session.jsonl --udp 127.0.0.1:54321": RUN,
    "gesturestream play-bvh models/clips/bye.bvh --udp 127.0.0.1:54321 --loop": RUN,
    "gesturestream serve --udp-target 127.0.0.1:54321": RUN,
    "gesturestream serve --vmc-target 127.0.0.1:39539": RUN,
    "gesturestream play-bvh models/clips/wave_right_hand.bvh --vmc 127.0.0.1:39539 --loop": RUN,
    "gesturestream render out.bvh -o strip.png --video out.mp4": RUN,
    # benchmarks take minutes to hours at these sizes (their figures: docs/BENCHMARKS.md);
    # tests/tools/test_bench_stream.py runs each scenario small
    'gesturestream bench --scenario speech --sessions "" --realtime-sessions 10,25,50 --stagger-s 1': PARSE,
    "gesturestream bench --scenario offline": PARSE,
    "gesturestream bench --scenario stream --sessions 25,100 --passes-per-chunk 1": PARSE,
    "gesturestream bench --scenario instructions --sessions 8 --seconds 2 --against main": PARSE,  # test_bench_instructions
    "gesturestream bench --scenario instructions --side serving --sessions 8 --seconds 2": PARSE,  # test_bench_instructions
    "gesturestream bench --scenario instructions --side framing --seconds 4": PARSE,  # test_bench_instructions
    "gesturestream bench --sessions 1,10,50,100": PARSE,
    # no camera on a build machine; the same paths from a video file: the talk.mp4 row,
    # tests/tools/test_video_tracking.py
    "gesturestream track --camera 0 --url ws://127.0.0.1:8765/": PARSE,
    "gesturestream track talk.mp4 --vmc 127.0.0.1:39539 --bvh talk.bvh": RUN,
    "gesturestream track --camera 0 --udp 127.0.0.1:54321 --mirror": PARSE,
    "gesturestream generate speech.wav --words speech.tsv -o offline.bvh --curves face.csv": RUN,
    "gesturestream client --wav speech.wav --curves face.csv": RUN,
    "gesturestream render face.csv -o faces.png --audio speech.wav": RUN,
    "gesturestream serve --livelinkface-target 127.0.0.1:11111": RUN,
    "gesturestream client --wav speech.wav --target-skeleton mixamo --bvh mixamo.bvh": RUN,
    "gesturestream generate speech.wav -o mannequin.bvh --target-skeleton ue5-mannequin": RUN,
}


def _line(text: str) -> str:
    """The one README line that has ``text`` (rows are found by what they say, not where they are)."""
    (line,) = [line for line in COMMANDS if text in line]
    return line


def readme_use_it_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    section = text.split("\n## Use it\n", 1)[1].split("\n## ", 1)[0]
    lines = []
    for block in re.findall(r"```sh\n(.*?)```", section, flags=re.DOTALL):
        for line in block.splitlines():
            command = re.split(r"\s{2,}#", line)[0].strip()
            if "gesturestream " in command and not command.startswith("#"):
                lines.append(command)
    return lines


def test_every_use_it_command_of_the_readme_is_checked_here():
    assert readme_use_it_commands() == list(COMMANDS)


@pytest.mark.parametrize("line", [line for line, how in COMMANDS.items() if how == PARSE])
def test_the_commands_not_run_here_parse(line):
    argv = shlex.split(line.split("|")[-1])[1:]
    build_parser().parse_args(argv)  # argparse exits (SystemExit) on an unknown option or value


# ------------------------------------------------------------------ run as written


class Workspace:
    def __init__(self, folder: Path, server_port: int) -> None:
        self.folder, self.server_port = folder, server_port

    def sh(self, line: str, stdin: Path | None = None, timeout_s: float = 300) -> subprocess.CompletedProcess[str]:
        env = {**os.environ, "PATH": f"{BIN}{os.pathsep}{os.environ['PATH']}"}
        with open(stdin or os.devnull, "rb") as source:
            result = subprocess.run(
                ["bash", "-c", line], cwd=self.folder, env=env, stdin=source, capture_output=True, text=True,
                timeout=scaled(timeout_s),
            )  # fmt: skip
        assert result.returncode == 0, f"{line}\n{result.stdout[-2000:]}\n{result.stderr[-4000:]}"
        return result

    def with_server(self, line: str) -> str:
        address = f"ws://127.0.0.1:{self.server_port}/"
        if "ws://127.0.0.1:8765/" in line:
            return line.replace("ws://127.0.0.1:8765/", address)
        return f"{line} --url {address}"


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    folder = tmp_path_factory.mktemp("readme")
    samples, rate = soundfile.read(FIXTURES / "speech_hello.wav", dtype="int16")
    soundfile.write(folder / "speech.wav", samples[: 4 * rate], rate, subtype="PCM_16")
    words = [line.split("\t") for line in (FIXTURES / "speech_hello.tsv").read_text().splitlines() if line.strip()]
    (folder / "speech.tsv").write_text("".join("\t".join(w) + "\n" for w in words if float(w[1]) <= 4.0))
    (folder / "takes").mkdir()
    for index, seconds in enumerate((1.5, 2.5, 2.0)):
        soundfile.write(folder / "takes" / f"take{index}.wav", samples[rate : rate + int(seconds * rate)], rate)
    (folder / "models").mkdir()
    (folder / "models" / "clips").symlink_to(ROOT / "models" / "clips")
    server = subprocess.Popen(
        [str(BIN / "gesturestream"), "serve", "--ws-port", "0", "--tcp-port", "off", "--log-level", "WARNING"],
        stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )  # fmt: skip
    try:
        assert server.stdout is not None
        line = server.stdout.readline()
        assert "websocket on" in line, line
        yield Workspace(folder, int(line.split("websocket on ")[1].split(",")[0].rsplit(":", 1)[1]))
    finally:
        server.terminate()
        server.wait(scaled(30))


def _receiver() -> socket.socket:
    receiver = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    receiver.bind(("127.0.0.1", 0))
    receiver.settimeout(scaled(30))
    return receiver


def _datagrams(receiver: socket.socket, count: int) -> list[bytes]:
    return [receiver.recvfrom(65536)[0] for _ in range(count)]


def _until_stopped(line: str, workspace: Workspace, check) -> None:
    """A line that runs until stopped: start it, check what it sends, stop it (Ctrl-C)."""
    env = {**os.environ, "PATH": f"{BIN}{os.pathsep}{os.environ['PATH']}", "PYTHONUNBUFFERED": "1"}
    process = subprocess.Popen(["bash", "-c", f"exec {line}"], cwd=workspace.folder, env=env, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        check(process)
    finally:
        process.send_signal(signal.SIGINT)
        try:
            process.wait(scaled(30))
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


def test_client_streams_the_speech_file_with_its_words(workspace):
    line = next(iter(COMMANDS))
    result = workspace.sh(workspace.with_server(line))
    stats = json.loads(result.stdout)
    assert stats["frames"] == 120 and stats["errors"] == []  # 4 s at 30 fps
    assert read_bvh(workspace.folder / "out.bvh").frame_count == 120
    assert json.loads((workspace.folder / "session.jsonl").read_text().splitlines()[0])["format"] == "gesturestream-recording"


def test_client_from_a_microphone_on_stdin(workspace):
    line = list(COMMANDS)[1]
    samples, rate = soundfile.read(workspace.folder / "speech.wav", dtype="int16")
    import soxr

    microphone = soxr.resample(samples.astype(np.float32) / 32768, rate, 16000)
    (workspace.folder / "microphone.raw").write_bytes((np.clip(microphone, -1, 1) * 32767).astype("<i2").tobytes())
    gesturestream_part = line.split("|", 1)[1].strip()  # arecord's part: the microphone, here a file
    result = workspace.sh(workspace.with_server(gesturestream_part), stdin=workspace.folder / "microphone.raw")
    assert json.loads(result.stdout)["frames"] == 120


def test_render_the_received_motion_with_its_speech(workspace):
    workspace.sh(list(COMMANDS)[2])
    assert (workspace.folder / "strip.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    _assert_video_with_audio(workspace.folder / "out.mp4", audio=True)


def test_generate_offline_with_words_and_a_video(workspace):
    workspace.sh(list(COMMANDS)[3])
    assert read_bvh(workspace.folder / "offline.bvh").frame_count == 120
    _assert_video_with_audio(workspace.folder / "offline.mp4", audio=True)


def test_generate_a_batch_of_takes(workspace):
    result = workspace.sh(list(COMMANDS)[4])
    assert "3 files" in result.stdout
    frames = {path.stem: read_bvh(path).frame_count for path in (workspace.folder / "generated").glob("*.bvh")}
    assert frames == {"take0": 45, "take1": 75, "take2": 60}


def test_play_two_clips_then_replay_and_compare(workspace):
    workspace.sh(workspace.with_server(list(COMMANDS)[5]))
    recorded = read_bvh(workspace.folder / "out.bvh").frame_count
    assert recorded > 60
    result = workspace.sh(list(COMMANDS)[6].replace("ws://127.0.0.1:8765/", f"ws://127.0.0.1:{workspace.server_port}/"))
    assert json.loads(result.stdout)["identical"] is True


def test_replay_a_recording_to_epics_plugin(workspace):
    receiver = _receiver()
    line = list(COMMANDS)[7].replace("127.0.0.1:54321", f"127.0.0.1:{receiver.getsockname()[1]}")
    datagrams: list[bytes] = []
    receiver.settimeout(scaled(60))  # the first: the command starts (imports) first, slowly on a busy machine

    def collect() -> None:  # while the replay plays: a socket buffer holds ~50 of these
        while True:
            try:
                datagrams.append(receiver.recvfrom(65536)[0])
            except TimeoutError:
                return
            receiver.settimeout(1.0)  # then a second without one: the replay has ended

    collector = threading.Thread(target=collect)
    collector.start()
    workspace.sh(line)
    collector.join()
    assert len(datagrams) == read_bvh(workspace.folder / "out.bvh").frame_count
    assert len(parse_like_jsonlivelink(datagrams[0])[1]) == 22


def test_play_a_bvh_to_epics_plugin_in_a_loop(workspace):
    receiver = _receiver()
    line = list(COMMANDS)[8].replace("127.0.0.1:54321", f"127.0.0.1:{receiver.getsockname()[1]}")
    loop_frames = read_bvh(ROOT / "models" / "clips" / "bye.bvh").frame_count

    def check(process):
        datagrams = _datagrams(receiver, loop_frames + 10)  # past the end: it loops
        assert all(len(parse_like_jsonlivelink(d)[1]) == 22 for d in datagrams[:: max(1, loop_frames // 5)])

    _until_stopped(line, workspace, check)


@pytest.mark.parametrize("sink", ["udp", "vmc"])
def test_serve_with_a_udp_or_vmc_target(workspace, sink):
    receiver = _receiver()
    line = list(COMMANDS)[9 if sink == "udp" else 10]
    line = re.sub(r"127\.0\.0\.1:(54321|39539)", f"127.0.0.1:{receiver.getsockname()[1]}", line)
    line += " --ws-port 0 --tcp-port off"  # beside the test's own server

    def check(process):
        started = process.stdout.readline()
        port = int(started.split("websocket on ")[1].split(",")[0].rsplit(":", 1)[1])
        workspace.sh(f"gesturestream client --play bye --url ws://127.0.0.1:{port}/")
        datagram = _datagrams(receiver, 1)[0]
        if sink == "udp":
            assert len(parse_like_jsonlivelink(datagram)[1]) == 22
        else:
            assert datagram.startswith(b"#bundle\x00")  # OSC bundles (tests/server/test_vmc.py parses them two ways)

    _until_stopped(line, workspace, check)


def test_play_a_bvh_to_a_vtuber_app(workspace):
    receiver = _receiver()
    line = list(COMMANDS)[11].replace("127.0.0.1:39539", f"127.0.0.1:{receiver.getsockname()[1]}")
    _until_stopped(line, workspace, lambda process: _check_osc(_datagrams(receiver, 40)))


def _check_osc(datagrams: list[bytes]) -> None:
    from pythonosc.osc_bundle import OscBundle

    bundle = OscBundle(datagrams[-1])
    addresses = {content.address for content in bundle}  # type: ignore[union-attr]
    assert {"/VMC/Ext/OK", "/VMC/Ext/Root/Pos", "/VMC/Ext/Bone/Pos"} <= addresses


def test_render_a_strip_and_a_silent_video(workspace):
    workspace.sh(list(COMMANDS)[12])
    _assert_video_with_audio(workspace.folder / "out.mp4", audio=False)


def test_track_a_video_to_a_vtuber_app_and_a_bvh(workspace):
    pytest.importorskip("mediapipe")
    from gesturestream.tools.commands.track import astronaut_video

    astronaut_video(workspace.folder / "talk.mp4", frames=30)  # the test photograph, panned: a person in view
    receiver = _receiver()
    line = next(c for c in COMMANDS if c.startswith("gesturestream track talk.mp4"))
    line = line.replace("127.0.0.1:39539", f"127.0.0.1:{receiver.getsockname()[1]}")
    result = workspace.sh(line)
    assert result.stderr == ""  # MediaPipe's, TFLite's, OpenCV's and protobuf's own lines stay hidden (--verbose shows them)
    summary = json.loads(result.stdout)
    assert summary["frames"] == 30 and summary["with_a_person"] >= 25
    assert read_bvh(workspace.folder / "talk.bvh").frame_count == summary["frames_out"]
    _check_osc(_datagrams(receiver, 5))


def _assert_video_with_audio(path: Path, audio: bool) -> None:
    import imageio_ffmpeg

    probe = subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-hide_banner", "-i", str(path)], capture_output=True, text=True)
    assert "Video: h264" in probe.stderr, probe.stderr
    assert ("Audio: aac" in probe.stderr) == audio, probe.stderr


# ------------------------------------------------------------------ the face


def _face_rows(path: Path) -> list[list[str]]:
    import csv

    from gesturestream.models.face.model import ARKIT_CURVES

    rows = list(csv.reader(path.open()))
    assert rows[0] == ["Timecode", "BlendShapeCount", *ARKIT_CURVES]
    return rows[1:]


def test_the_face_offline_from_a_session_and_drawn(workspace):
    generate, client, render = (
        _line(text) for text in ("offline.bvh --curves face.csv", "client --wav speech.wav --curves", "render face.csv")
    )
    workspace.sh(generate)
    offline = _face_rows(workspace.folder / "face.csv")
    assert len(offline) == 120 and max(float(row[2 + 17]) for row in offline) > 0.15  # JawOpen opens
    workspace.sh(workspace.with_server(client))
    streamed = _face_rows(workspace.folder / "face.csv")
    assert len(streamed) == 120 and [row[0] for row in streamed] == [row[0] for row in offline]
    # The wire carries curves at CURVE_DECIMALS, the offline CSV its 6 significant digits.
    step = 0.5 * 10**-CURVE_DECIMALS + 2e-6
    np.testing.assert_allclose(np.array(streamed)[:, 2:].astype(float), np.array(offline)[:, 2:].astype(float), atol=step)
    workspace.sh(render)
    assert (workspace.folder / "faces.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_serve_with_a_live_link_face_target(workspace):
    from gesturestream.protocol.livelinkface import decode

    receiver = _receiver()
    line = _line("--livelinkface-target")
    line = line.replace("127.0.0.1:11111", f"127.0.0.1:{receiver.getsockname()[1]}")
    line += " --ws-port 0 --tcp-port off"

    def check(process):
        started = process.stdout.readline()
        port = int(started.split("websocket on ")[1].split(",")[0].rsplit(":", 1)[1])
        workspace.sh(f"gesturestream client --wav speech.wav --url ws://127.0.0.1:{port}/")
        packet = decode(_datagrams(receiver, 1)[0])
        assert packet.device_id == "gesturestream" and len(packet.values) == 61

    _until_stopped(line, workspace, check)


def test_a_session_and_a_generated_file_in_another_skeleton(workspace):
    """The README's "Your skeleton" lines: the BVH written is the preset's rig, read by bvhio."""
    import bvhio

    from gesturestream.models.motion.skeleton_map import TargetSkeleton

    for line, out, preset in (
        (_line("--target-skeleton mixamo"), "mixamo.bvh", "mixamo"),
        (_line("--target-skeleton ue5-mannequin"), "mannequin.bvh", "ue5-mannequin"),
    ):
        workspace.sh(workspace.with_server(line) if " client " in f" {line} " else line)
        motion = read_bvh(workspace.folder / out)
        assert motion.frame_count == 120  # 4 s at 30 fps
        assert sorted(motion.skeleton.names) == sorted(TargetSkeleton.preset(preset).skeleton.names)
        root = bvhio.readAsHierarchy(str(workspace.folder / out))
        root.loadPose(60)
        heights = {joint.Name: joint.PositionWorld.y for joint, _, _ in root.layout()}
        head = "mixamorig:Head" if preset == "mixamo" else "head"
        assert 140 < heights[head] < 180  # a standing adult, in cm
