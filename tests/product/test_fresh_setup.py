"""The README's serve command on a fresh clone (issue 31): a copy of this checkout's files
(what `git clone` would give), a brand-new venv made by the interpreter's own `venv`
module with the tools it brings (Python 3.11's carries setuptools 65, which cannot read
pyproject.toml's licence field), the set-up exactly as `scripts/serve` runs it, then the
server it installed streaming a speech session.

System tier: it installs the runtime dependencies into the copy (from pip's cache when
the machine has one: a minute or two; ~630 MB in the temporary folder)."""

import asyncio
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from gesturestream.protocol import client as messages
from gesturestream.tools.client.run import read_speech_pcm16, run_session, speech_inputs
from tests.conftest import FIXTURES, scaled

ROOT = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.system


def _clone_files(destination: Path) -> None:
    """The files a clone of this checkout holds: tracked ones, and new ones git does not ignore."""
    listed = subprocess.run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard", "-z"],
        cwd=ROOT, capture_output=True, check=True,
    ).stdout.decode().split("\0")  # fmt: skip
    for name in filter(None, listed):
        source = ROOT / name
        if source.is_file():  # a file deleted but not yet committed is listed too
            (destination / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, destination / name)


async def test_scripts_serve_set_up_works_in_a_brand_new_venv(tmp_path):
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("needs a git checkout to copy as a clone")
    clone = tmp_path / "clone"
    _clone_files(clone)
    base_python = getattr(sys, "_base_executable", sys.executable)  # the interpreter under this test's venv
    env = {key: value for key, value in os.environ.items() if key not in ("VIRTUAL_ENV", "PYTHONPATH", "PYTHONHOME")}
    env["PYTHON"] = base_python
    # scripts/serve is `scripts/setup serve`, then `exec .venv/bin/gesturestream serve "$@"`: the
    # set-up is run as it is, the serve with a free port so the test can find it.
    setup = await asyncio.to_thread(
        subprocess.run, ["scripts/setup", "serve"], cwd=clone, env=env, capture_output=True, text=True, timeout=scaled(1500)
    )
    assert setup.returncode == 0, setup.stderr[-4000:]
    installed = subprocess.run(
        [str(clone / ".venv/bin/python"), "-c", "import torch"], capture_output=True, text=True, cwd=tmp_path
    )
    assert installed.returncode != 0, "the serve set-up installed torch (the test extras), not only the runtime"
    server = await asyncio.create_subprocess_exec(
        str(clone / ".venv/bin/gesturestream"), "serve", "--ws-port", "0", "--tcp-port", "off", "--log-level", "WARNING",
        cwd=clone, env={**env, "PYTHONUNBUFFERED": "1"}, stdout=asyncio.subprocess.PIPE,
    )  # fmt: skip
    try:
        assert server.stdout is not None
        line = (await asyncio.wait_for(server.stdout.readline(), scaled(120))).decode()
        assert "websocket on" in line, line
        port = int(line.split("websocket on ")[1].split(",")[0].rsplit(":", 1)[1])
        pcm, rate = read_speech_pcm16(FIXTURES / "speech_hello.wav")
        start = messages.start(source="speech", pacing="asap", speaker=3, sample_rate_hz=rate, words_wait_s=0.0)
        result = await asyncio.wait_for(
            run_session(f"ws://127.0.0.1:{port}/", start, speech_inputs(pcm, rate, [], 20, realtime=False)), scaled(120)
        )
    finally:
        server.terminate()
        await server.wait()
    assert result.end is not None and result.errors == []
    assert len(result.frames) == len(pcm) // 2 * 30 // rate  # every frame of the 12.8 s of speech
    assert result.ready["model"]["version"] == "tokens-paced-2026-12-24"  # the bundled model, from the clone's install
