import gc
import os
from pathlib import Path

import pytest

from gesturestream.models.motion.clips import BUNDLED_CLIP_DIR, ClipLibrary

FIXTURES = Path(__file__).parent / "fixtures"
GENEA_SKELETON = FIXTURES / "genea2022_skeleton.bvh"
BANDAI_CLIPS = sorted(BUNDLED_CLIP_DIR.glob("*.bvh"))

# Scales every wait in the socket tests, for slow or loaded machines.
TIMEOUT_SCALE = float(os.environ.get("GESTURESTREAM_TEST_TIMEOUT_SCALE", "1"))


def pytest_sessionstart(session):
    """librosa's numba cache made in this one process before any test starts servers,
    inference children or torchrun workers that import librosa together (a race there
    can leave cache files that crash a later call: models/speech/audio_features.warm_librosa_cache)."""
    from gesturestream.models.speech.audio_features import warm_librosa_cache

    warm_librosa_cache()


# Every test carries exactly one tier (pyproject.toml's markers; docs/ARCHITECTURE.md
# "Tests"): a module's `pytestmark`, or each test's own where a module mixes tiers.
TIERS = ("unit", "sockets", "system", "browser", "training")
# Fixtures that open real sockets: a test using one is not a unit test.
SOCKET_FIXTURES = {"server", "ws_url", "tcp_url", "speech_server"}


def pytest_collection_modifyitems(config, items):
    wrong = []
    for item in items:
        tiers = sorted({mark.name for mark in item.iter_markers() if mark.name in TIERS})
        if len(tiers) != 1:
            wrong.append(f"{item.nodeid}: {', '.join(tiers) or 'no tier'}")
        elif tiers == ["unit"] and SOCKET_FIXTURES & set(getattr(item, "fixturenames", ())):
            wrong.append(f"{item.nodeid}: unit, but it uses a server fixture")
    if wrong:
        raise pytest.UsageError("each test needs exactly one tier marker of " + ", ".join(TIERS) + ":\n  " + "\n  ".join(wrong))


def scaled(seconds: float) -> float:
    return seconds * TIMEOUT_SCALE


async def until(condition, timeout_s: float) -> None:
    """Wait until ``condition()`` holds; fail after ``timeout_s`` (scaled)."""
    import asyncio
    import time

    deadline = time.monotonic() + scaled(timeout_s)
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        await asyncio.sleep(0.02)


async def inference_ready(server) -> None:
    """Wait for a server's inference child to have loaded the model, so timing checks
    measure serving, not its start (sessions that start sooner wait for it: tested apart)."""
    import asyncio

    for _ in range(int(scaled(600))):
        if server.scheduler is not None and server.scheduler.state == "ready":
            return
        await asyncio.sleep(0.05)
    raise AssertionError("the inference child did not start")


async def http_get(port: int, path: str) -> str:
    """The server's whole plain-HTTP answer to ``GET path`` (status line, headers, body)."""
    import asyncio

    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    writer.write(f"GET {path} HTTP/1.1\r\nHost: localhost\r\n\r\n".encode())
    response = (await asyncio.wait_for(reader.read(65536), scaled(5))).decode()
    writer.close()
    return response


@pytest.fixture(autouse=True)
def frozen_heap():
    """What the process holds before a test is frozen while it runs, as ``serve`` freezes
    what starting made (server/gc_tuning.py). Else a full collection of this process's
    heap -- 660,000 objects after the suite's imports and earlier tests, 250-400 ms a
    collection (measured) -- can stall the servers and clients a socket test runs on this
    one loop (seen: a 0.45 s gap between a healthy session's frames). Both calls are
    constant time; unfreezing hands what was frozen back to the collector."""
    gc.freeze()
    yield
    gc.unfreeze()


@pytest.fixture
def bandai_clip() -> Path:
    return BUNDLED_CLIP_DIR / "bye.bvh"


@pytest.fixture
async def server():
    """A real server on ephemeral ports (WebSocket + TCP) over the bundled clips."""
    from gesturestream.server.app import GestureServer
    from gesturestream.server.config import ServerConfig

    instance = GestureServer(ServerConfig(ws_port=0, tcp_port=0))
    await instance.start()
    yield instance
    await instance.stop()


@pytest.fixture
def ws_url(server) -> str:
    return f"ws://127.0.0.1:{server.ws_port}/"


@pytest.fixture
def tcp_url(server) -> str:
    return f"tcp://127.0.0.1:{server.tcp_port}"


def _train_tiny(root: Path, extra_args: list[str]) -> dict[str, Path]:
    """A real train -> export -> parity run on a tiny corpus (seconds): the store, the
    run directory and the exported model directory. Needs the train extra (torch)."""
    pytest.importorskip("torch")
    import argparse

    from gesturestream.models.dataset.feature_store import build_feature_store
    from gesturestream.tools import export_onnx
    from gesturestream.training import config as train_config
    from gesturestream.training import train
    from tests.corpus_helpers import make_corpus

    make_corpus(root / "corpus", "bandai")
    store = build_feature_store(root / "corpus", root / "store")
    parser = argparse.ArgumentParser()
    train_config.add_arguments(parser)
    args = parser.parse_args(
        [str(store), "-o", str(root / "run"), *TINY_TRAINING_ARGS, "--lookahead-ms", "100", "--threads", "1", *extra_args]
    )
    train.main(args)
    code = export_onnx.main(
        [str(root / "run" / "best.pt"), "-o", str(root / "model"), "--store", str(store), "--min-keyframes", "200"]
    )
    assert code == 0, "export parity failed"
    return {"store": store, "run": root / "run", "model": root / "model", "corpus": root / "corpus"}


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory):
    return _train_tiny(tmp_path_factory.mktemp("tiny-model"), [])


@pytest.fixture(scope="session")
def tiny_token_model(tmp_path_factory):
    """The tiny model with pose tokens (`train --pose-tokens 4`), exported and parity-checked."""
    return _train_tiny(tmp_path_factory.mktemp("tiny-token-model"), ["--pose-tokens", "4"])


TINY_TRAINING_ARGS = [
    "--steps", "12", "--semantic-steps", "4", "--batch", "2", "--validate-every", "6", "--log-every", "3",
    "--checkpoint-every", "6", "--d-model", "32", "--layers", "1", "--heads", "2", "--ff-size", "64",
]  # fmt: skip


@pytest.fixture(scope="session")
def onnx_model(tiny_model):
    from gesturestream.models.speech.onnx_model import OnnxGestureModel

    return OnnxGestureModel.load(tiny_model["model"])


@pytest.fixture(scope="session")
def paced_onnx_model(tiny_token_model, tmp_path_factory):
    """The tiny token model exported again with pacing (its look-ahead is 3 frames, so
    the pacing looks 1 ahead and smooths over 3: it reaches 2)."""
    from gesturestream.models.speech.onnx_model import OnnxGestureModel
    from gesturestream.training.export import export

    out = tmp_path_factory.mktemp("paced-model")
    pacing = {"min_follow": 0.02, "follow_power": 2.0, "offhand_power_factor": 2.0, "lookahead_frames": 1}
    export(tiny_token_model["run"] / "best.pt", out, store_dir=tiny_token_model["store"], voice_pacing=pacing)
    return OnnxGestureModel.load(out)


@pytest.fixture(scope="session")
def stance_onnx_model(token_onnx_model, tmp_path_factory):
    """The tiny token model with the stance turned on (`export_onnx.py --restamp DIR
    --stance on`: planted feet and weight shifts, models/motion/stance.py); no pacing,
    so poses can be framed without audio."""
    import shutil

    from gesturestream.models.speech.onnx_model import OnnxGestureModel
    from gesturestream.training.export import main

    out = tmp_path_factory.mktemp("stance-model") / "model"
    shutil.copytree(token_onnx_model.directory, out)
    assert main(["--restamp", str(out), "--stance", "on"]) == 0
    return OnnxGestureModel.load(out)


@pytest.fixture(scope="session")
def token_onnx_model(tiny_token_model):
    from gesturestream.models.speech.onnx_model import OnnxGestureModel

    return OnnxGestureModel.load(tiny_token_model["model"])


@pytest.fixture(scope="session")
def word_vectors():
    from gesturestream.models.speech.word_vectors import WordVectors

    return WordVectors.load()


@pytest.fixture
async def speech_server(onnx_model):
    """A real server with the tiny exported model loaded, on ephemeral ports."""
    from gesturestream.server.app import GestureServer
    from gesturestream.server.config import ServerConfig

    instance = GestureServer(ServerConfig(ws_port=0, tcp_port=0), model=onnx_model)
    await instance.start()
    yield instance
    await instance.stop()


@pytest.fixture(scope="module")
def library():
    """The bundled clip library."""
    return ClipLibrary.load()


@pytest.fixture(scope="module")
def bandai(library):
    """The bundled (Bandai Namco) skeleton as a humanoid, from the library's rest pose."""
    from gesturestream.models.motion.humanoid import MAP_DIR, HumanoidMap, Retarget

    return Retarget(
        library.skeleton, HumanoidMap.load(MAP_DIR / "bandai-namco.json"), library.rest_translations, library.rest_rotations
    )
