"""The built wheel on its own: one ``gesturestream`` namespace in site-packages, the data it
needs inside it, and a ``serve`` started from it (no clone on the path, not even the clone's
editable install) streaming a clip session and a speech session with the bundled model,
frame for frame what the clone's own server streams."""

import asyncio
import os
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

from gesturestream.protocol import client as messages
from gesturestream.tools.client.run import read_speech_pcm16, read_words_tsv, run_session, speech_inputs
from tests.conftest import FIXTURES, scaled

pytestmark = pytest.mark.system  # the built wheel alone, a server from it

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def installed_wheel(tmp_path_factory):
    """The wheel pip builds from this checkout, unpacked the way pip installs it."""
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation", "-w", str(out), str(ROOT)],
        check=True, capture_output=True, timeout=300,
    )  # fmt: skip
    (wheel,) = out.glob("gesturestream-*.whl")
    site = out / "site"
    with zipfile.ZipFile(wheel) as archive:
        archive.extractall(site)
    return site


def test_the_wheel_installs_one_namespace_with_its_data(installed_wheel):
    top_level = {path.name for path in installed_wheel.iterdir()}
    assert top_level == {"gesturestream", "gesturestream-0.1.0.dist-info"}  # no bare models/, tools/, ...
    package = installed_wheel / "gesturestream"
    assert {path.name for path in package.iterdir()} >= {"models", "protocol", "server", "tools", "training"}
    for needed in (
        "models/default/encoder.onnx", "models/default/decoder_step.onnx", "models/default/MODEL_CARD.md",
        "models/clips/wave_right_hand.bvh", "models/clips/LICENSE-CC-BY-NC-4.0.txt",
        "models/word_vectors/minilm_wordpiece_int8.npz",
        "protocol/schema.json", "tools/export_onnx.py", "tools/corpus/prosody.py", "server/py.typed",
        "models/humanoid_maps/bandai-namco.json", "models/humanoid_maps/genea-2022.json",
        "models/target_skeletons/mixamo.json", "models/target_skeletons/ue5-mannequin.json", "models/target_skeletons/vrm.json",
        "server/viewer_page/index.html", "server/viewer_page/three.module.min.js", "server/viewer_page/THREE-LICENSE.txt",
    ):  # fmt: skip
        assert (package / needed).is_file(), needed
    entry_points = (installed_wheel / "gesturestream-0.1.0.dist-info" / "entry_points.txt").read_text()
    assert "gesturestream = gesturestream.tools.cli:main" in entry_points


async def _serve(python_args: list[str], env: dict[str, str], cwd: Path) -> tuple[asyncio.subprocess.Process, int]:
    process = await asyncio.create_subprocess_exec(
        sys.executable, *python_args, "serve", "--ws-port", "0", "--tcp-port", "off", "--log-level", "WARNING",
        stdout=asyncio.subprocess.PIPE, env={**env, "PYTHONUNBUFFERED": "1"}, cwd=cwd,
    )  # fmt: skip
    assert process.stdout is not None
    line = (await asyncio.wait_for(process.stdout.readline(), scaled(90))).decode()
    assert "websocket on" in line, line
    return process, int(line.split("websocket on ")[1].split(",")[0].rsplit(":", 1)[1])


async def _clip_and_speech_frames(port: int) -> tuple[list, list]:
    url = f"ws://127.0.0.1:{port}/"

    # Played at 0.5 s: frames 0-14 show the rest pose, then the clip.
    async def plays(connection, ready):
        await connection.send(messages.play("raise_right_hand", at_s=0.5, blend_s=0.3))
        await connection.send(messages.end())

    clip = await run_session(url, messages.start(source="clip"), plays)
    pcm, rate = read_speech_pcm16(FIXTURES / "speech_hello.wav")
    start = {"source": "speech", "pacing": "asap", "speaker": 3, "seed": 1, "words_wait_s": 1.0}
    words = read_words_tsv(FIXTURES / "speech_hello.tsv")
    speech = await run_session(
        url, messages.start(**start, sample_rate_hz=rate), speech_inputs(pcm, rate, words, 20, realtime=False)
    )
    assert clip.end is not None and speech.end is not None
    return clip.frames, speech.frames


async def test_a_server_run_from_the_wheel_alone_streams_what_the_clone_streams(installed_wheel, tmp_path):
    # -S: no site-packages .pth files, so the clone's editable install is not seen; the
    # dependencies come from this venv's site-packages, gesturestream only from the wheel.
    dependencies = sysconfig.get_paths()["purelib"]
    wheel_env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(installed_wheel), dependencies])}
    wheel_env.pop("PYTHONSAFEPATH", None)
    servers = []
    try:
        servers.append(await _serve(["-S", "-m", "gesturestream.tools.cli"], wheel_env, tmp_path))
        probe = subprocess.run(
            [sys.executable, "-S", "-c", "import gesturestream.models.speech.onnx_model as m, sys; print(m.__file__); "
             "print(any(name.split('.')[0] in ('models', 'server', 'tools') for name in sys.modules))"],
            env=wheel_env, cwd=tmp_path, capture_output=True, text=True, check=True,
        )  # fmt: skip
        module_file, bare_names = probe.stdout.split()
        assert Path(module_file).is_relative_to(installed_wheel) and bare_names == "False"
        wheel_clip, wheel_speech = await _clip_and_speech_frames(servers[0][1])
        servers.append(await _serve(["-m", "gesturestream.tools.cli"], dict(os.environ), ROOT))
        clone_clip, clone_speech = await _clip_and_speech_frames(servers[1][1])
    finally:
        for process, _ in servers:
            process.terminate()
            await process.wait()
    assert len(wheel_clip) > 30 and len(wheel_speech) > 30
    assert wheel_clip == clone_clip, _first_difference(wheel_clip, clone_clip)
    assert wheel_speech == clone_speech, _first_difference(wheel_speech, clone_speech)


def _first_difference(ours: list, theirs: list) -> str:
    differing = [index for index, (a, b) in enumerate(zip(ours, theirs, strict=False)) if a != b]
    return f"{len(ours)} vs {len(theirs)} frames; {len(differing)} differ, from {differing[:5]}"
