"""A minimal PX4 ULog writer for the tests, from the format's specification (PX4 docs, "ULog
File Format"): the 16-byte header, the flag bits, one format and one subscription per topic,
then the data messages in time order. pyulog reads what it writes."""

import struct
from pathlib import Path

MAGIC = b"ULog\x01\x12\x35"
#: struct codes of the ULog field types used here.
CODES = {"uint64_t": "Q", "float": "f", "uint8_t": "B"}


def _message(kind: str, payload: bytes) -> bytes:
    return struct.pack("<HB", len(payload), ord(kind)) + payload


def _code(field_type: str) -> str:
    base, _, count = field_type.partition("[")
    return (count.rstrip("]") if count else "") + CODES[base]


def write_ulog(path: str | Path, topics: dict) -> Path:
    """``topics``: name -> (fields, rows); fields ``[(type, name), ...]`` start with
    ``("uint64_t", "timestamp")``, a row holds the values in that order (arrays flattened)."""
    out = bytearray(MAGIC + bytes([1]) + struct.pack("<Q", 0))
    out += _message("B", bytes(16) + struct.pack("<3Q", 0, 0, 0))
    for name, (fields, _) in topics.items():
        spec = "".join(f"{kind} {field};" for kind, field in fields)
        out += _message("F", f"{name}:{spec}".encode())
    data = []
    for msg_id, (name, (fields, rows)) in enumerate(topics.items()):
        out += _message("A", struct.pack("<BH", 0, msg_id) + name.encode())
        code = "<" + "".join(_code(kind) for kind, _ in fields)
        data += [(row[0], msg_id, struct.pack(code, *row)) for row in rows]
    for _, msg_id, payload in sorted(data, key=lambda d: (d[0], d[1])):
        out += _message("D", struct.pack("<H", msg_id) + payload)
    path = Path(path)
    path.write_bytes(bytes(out))
    return path
