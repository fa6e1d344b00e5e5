"""The import contracts (pyproject.toml, checked by lint-imports in the test command)
catch what they say: each is run here on a copy of the installed tree with one
violation injected, and must fail, naming the contract."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import gesturestream.server

pytestmark = pytest.mark.system

ROOT = Path(__file__).parents[2]
LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")
INSTALLED = Path(gesturestream.server.__file__).parents[1]  # the link tree's gesturestream/


def _lint_with(tmp_path: Path, module: str, line: str) -> subprocess.CompletedProcess[str]:
    tree = tmp_path / "gesturestream"
    shutil.copytree(INSTALLED, tree, symlinks=False)
    target = tree / module
    target.write_text(target.read_text() + f"\n{line}\n")
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    return subprocess.run(
        [str(LINT_IMPORTS), "--config", str(ROOT / "pyproject.toml"), "--no-cache"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip


@pytest.mark.parametrize(
    ("module", "line", "contract"),
    [
        ("server/sinks/base.py", "import gesturestream.server.app", "they never import the server that holds them"),
        ("server/sources/clip.py", "import gesturestream.server.connection", "they never import the server that holds them"),
        ("server/sinks/vmc.py", "import gesturestream.server.sources.clip", "an output never depends on an input"),
        ("models/motion/frame.py", "import gesturestream.server.framer", "never upwards"),
        ("models/motion/bvh.py", "import gesturestream.models.speech.words", "motion and face import nothing else of ours"),
        ("models/face/arkit.py", "import gesturestream.models.motion.rotations", "motion and face import nothing else of ours"),
        ("models/speech/words.py", "import gesturestream.models.dataset.genea", "motion and face import nothing else of ours"),
        ("tools/client/wire.py", "import gesturestream.tools.commands.generate", "cli -> bench -> commands -> corpus -> client"),
        ("server/framer.py", "import asyncio", "the server's pure parts do no I/O"),
        ("models/speech/audio_features.py", "import gesturestream.models.speech.batch", "cycles among a package's modules"),
    ],
)
def test_an_injected_violation_breaks_its_contract(tmp_path, module, line, contract):
    clean = _lint_with(tmp_path / "clean", "models/py.typed", "")
    assert clean.returncode == 0, clean.stdout[-2000:]
    broken = _lint_with(tmp_path / "broken", module, line)
    assert broken.returncode != 0
    report = " ".join(broken.stdout.split())  # lint-imports wraps long names
    assert f"{contract} BROKEN" in report, broken.stdout[-2000:]
