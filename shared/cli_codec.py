"""A decoder plugin for the `zenoh` command-line tool (PyPI zenoh-cli), so the key space reads as JSON:

    zenoh --cfg 'connect/endpoints:["tcp/127.0.0.1:7447"]' --cfg 'mode:"client"' \\
          subscribe -k 'skyhand/v1/sky1/**' --decoder skyhand
"""

from __future__ import annotations

import json

from shared.codec import DecodeError, decode_dict


def decode_to_json(key: object, payload: bytes) -> str:
    try:
        obj = decode_dict(payload)
    except DecodeError as exc:
        return json.dumps({"undecodable": exc.reason, "bytes": len(payload)})
    if isinstance(obj.get("jpeg"), bytes | bytearray):
        obj["jpeg"] = f"<{len(obj['jpeg'])} bytes of JPEG>"
    return json.dumps(obj, default=lambda o: o.hex() if isinstance(o, bytes | bytearray) else str(o))
