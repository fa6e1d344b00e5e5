"""Behaviour pinned: a fixed clip session and a fixed speech session in every format,
encoding, rotation order and coordinate convention, and the UDP JSONLiveLink datagrams,
against what was captured before the restructuring (issue 13). Clip sessions byte for
byte; speech sessions number for number within SPEECH_TOLERANCE, since the model's
kernels round differently on another CPU (tests/golden_capture.py says why, how they are
made and when to regenerate them)."""

import json

import numpy as np
import pytest

from tests.golden_capture import GOLDEN, SPEECH_REFERENCE, SPEECH_TOLERANCE, capture

pytestmark = pytest.mark.sockets


@pytest.mark.slow
async def test_the_wire_equals_the_golden_recordings():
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
    reference = np.load(SPEECH_REFERENCE)
    assert len(actual["speech"]) == 14  # 7 sessions, and their 7 UDP streams
    for name, (locations, rotations) in actual["speech"].items():
        if locations.shape != reference["locations"].shape:
            differences.append(f"{name}: {locations.shape[0]} frames (reference {reference['locations'].shape[0]})")
            continue
        location_cm = float(np.abs(locations - reference["locations"]).max())
        rotation = float(np.abs(rotations - reference["rotations"]).max())
        if location_cm > SPEECH_TOLERANCE["location_cm"] or rotation > SPEECH_TOLERANCE["rotation"]:
            differences.append(f"{name}: {location_cm:.2e} cm, {rotation:.2e} (quaternion) from the reference")
    assert not differences, "\n".join(differences)
