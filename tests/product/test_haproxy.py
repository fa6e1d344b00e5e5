"""Three replicas behind HAProxy (Debian's haproxy, deploy/haproxy/haproxy.cfg as shipped,
its addresses from the environment; tools/bench/replicas.py runs them): sessions spread by
least connections among the ready replicas, a drained replica finishes its sessions and
gets no new ones, a killed one costs only its own sessions (issue 35)."""

import os
from pathlib import Path

import pytest

from gesturestream.tools.bench.replicas import find_haproxy, replica_scenario

pytestmark = pytest.mark.system

CONFIG = Path(__file__).parents[2] / "deploy" / "haproxy" / "haproxy.cfg"
WORST_LATENESS_MS = 300  # the hardening bar (issue 32): a healthy session's worst frame lateness


@pytest.fixture
def haproxy() -> str:
    found = find_haproxy()
    if found is None:
        if os.environ.get("GESTURESTREAM_REQUIRE_HAPROXY"):
            pytest.fail("haproxy is not installed (.ci/run installs Debian's haproxy)")
        pytest.skip("haproxy is not installed (apt-get install haproxy)")
    return found


async def test_three_replicas_behind_haproxy_spread_drain_and_survive_a_kill(haproxy, tmp_path):
    figures = await replica_scenario(haproxy, CONFIG, websocket_sessions=45, tcp_sessions=15, workdir=tmp_path)
    print(figures)
    # 60 real-time sessions: 20 +- 5 on each replica.
    assert sum(figures["sessions_per_replica"]) == 60
    assert all(15 <= count <= 25 for count in figures["sessions_per_replica"]), figures["sessions_per_replica"]
    # The drained replica left the rotation, took none of the sessions started after,
    # finished its own (every frame, its client's end) and exited by itself.
    drain = figures["drain"]
    assert drain["newcomers_on_drained_replica"] == 0 and drain["newcomers_whole"] == drain["newcomers"]
    assert drain["drained_replica_exit_code"] == 0
    assert drain["out_of_rotation_s"] < 5
    # The killed replica cost only its own sessions, and each started again at once.
    kill = figures["kill"]
    assert kill["sessions_lost"] == kill["sessions_on_killed_replica"] > 0
    assert kill["started_again_whole"] == kill["sessions_lost"]
    # Every other session whole and on time: the drained replica's and the third's.
    assert figures["healthy_sessions"] == 60 - kill["sessions_lost"] == figures["healthy_whole"]
    assert figures["healthy_lateness_ms"]["max"] < WORST_LATENESS_MS, figures["healthy_lateness_ms"]
