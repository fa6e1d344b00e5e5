"""Behaviour pinned byte for byte: a fixed clip session and a fixed speech session in
every format, encoding, rotation order and coordinate convention, and the UDP
JSONLiveLink datagrams, against the digests captured before the restructuring (issue
13; tests/golden_capture.py says how they are made and when to regenerate them)."""

import json

from tests.golden_capture import GOLDEN, capture


async def test_the_wire_bytes_equal_the_golden_recordings():
    expected = json.loads(GOLDEN.read_text())
    actual = await capture()
    differences = []
    for group in ("sessions", "udp"):
        assert set(actual[group]) == set(expected[group]), group
        for name, digests in expected[group].items():
            got = actual[group][name]
            if got != digests:
                pairs = enumerate(zip(got, digests, strict=False))
                first = next((i for i, (a, b) in pairs if a != b), min(len(got), len(digests)))
                differences.append(f"{group}/{name}: {len(got)} messages (golden {len(digests)}), first difference at {first}")
    assert not differences, "\n".join(differences)
