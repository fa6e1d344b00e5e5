import os
from pathlib import Path

import pytest

from models.clips import BUNDLED_CLIP_DIR

FIXTURES = Path(__file__).parent / "fixtures"
GENEA_SKELETON = FIXTURES / "genea2022_skeleton.bvh"
BANDAI_CLIPS = sorted(BUNDLED_CLIP_DIR.glob("*.bvh"))

# Scales every wait in the socket tests, for slow or loaded machines.
TIMEOUT_SCALE = float(os.environ.get("GESTURESTREAM_TEST_TIMEOUT_SCALE", "1"))


def scaled(seconds: float) -> float:
    return seconds * TIMEOUT_SCALE


@pytest.fixture
def bandai_clip() -> Path:
    return BUNDLED_CLIP_DIR / "bye.bvh"


@pytest.fixture
async def server():
    """A real server on ephemeral ports (WebSocket + TCP) over the bundled clips."""
    from server.app import GestureServer
    from server.config import ServerConfig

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
