"""JSON and msgpack encoding of message objects; decode errors become PeerErrors."""

from __future__ import annotations

import json
from typing import Any

import msgpack

from gesturestream.protocol.errors import PeerError


def decode_json(payload: bytes | str) -> Any:
    try:
        return json.loads(payload)
    except (ValueError, RecursionError) as error:  # UnicodeDecodeError is a ValueError
        raise PeerError("malformed_message", f"invalid JSON: {error}") from None


def decode_msgpack(payload: bytes) -> Any:
    try:
        return msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except (ValueError, msgpack.UnpackException, TypeError, RecursionError) as error:
        raise PeerError("malformed_message", f"invalid msgpack: {error}") from None


def encode_json(obj: Any) -> str:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False)


def encode_msgpack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)
