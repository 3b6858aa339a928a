"""The frame packet has one schema (app.supervision.frames.HEADER_FIELDS): what the server sends
holds to it, and the dashboard's reader (static/app.js) reads nothing else and the same
byte layout. A field renamed on one side fails here, not in a surgeon's browser."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from app.supervision.frames import HEADER_FIELDS, encode_packet, split_packet

APP_JS = Path(__file__).resolve().parents[2] / "static" / "app.js"


def _function(source: str, name: str) -> str:
    """The text of a top-level function of app.js (to its closing brace at column 0)."""
    match = re.search(rf"^(async )?function {name}\(.*?^\}}", source, re.S | re.M)
    assert match, f"app.js has no function {name}"
    return match.group(0)


def fields_read(reader: str) -> set[str]:
    """The header fields a reader's code reads: `header.x`, and `h.x` (draw's name for it)."""
    return set(re.findall(r"\bheader\.(\w+)", reader)) | set(re.findall(r"\bh\.(\w+)", reader))


def packet(with_layers: bool):
    image = np.full((24, 32, 3), 90, np.uint8)
    layers = None
    if with_layers:
        layers = {"probability": np.full((6, 8), 0.7), "region": np.ones((6, 8), bool),
                  "age": np.arange(48, dtype=float).reshape(6, 8), "start": (3, 4),
                  "end": (20, 30), "trajectory": np.array([[3, 4], [10, 12], [20, 30]])}
    extra = {"trial_id": "t1", "phase": "PROPOSED",
             "proposal": {"id": "t1.1", "status": "open", "path_px": [[3, 4], [20, 30]]}}
    return encode_packet(7, image, layers, 1.25, extra)


def test_every_header_field_sent_is_in_the_schema_with_its_type():
    for with_layers in (False, True):
        header, jpeg, png = split_packet(packet(with_layers).wire)
        assert set(header) <= set(HEADER_FIELDS), set(header) - set(HEADER_FIELDS)
        for name, (types, always, _) in HEADER_FIELDS.items():
            if always:
                assert name in header, name
            if name in header:
                assert isinstance(header[name], types), (name, header[name])
        assert jpeg[:2] == b"\xff\xd8" and len(jpeg) == header["jpeg_bytes"]
        assert (png[:4] == b"\x89PNG") is with_layers


def test_the_dashboard_reads_only_schema_fields_and_the_same_layout():
    source = APP_JS.read_text()
    reader = _function(source, "showFrame") + _function(source, "draw")
    read = fields_read(reader)
    assert read, "the reader reads no header field: the pattern no longer finds them"
    assert read <= set(HEADER_FIELDS), read - set(HEADER_FIELDS)
    # The length prefix is big-endian (DataView's default; struct's ">I"), at offset 0.
    assert re.search(r"getUint32\(0\)", reader), "the length prefix is read otherwise"
    assert "4 + headerLength" in reader and "header.jpeg_bytes" in reader


def test_a_field_the_dashboard_reads_but_the_schema_lacks_is_caught():
    reader = "function draw() {\n  const h = ui.header;\n  h.widht + header.sent_at;\n}\n"
    assert fields_read(reader) - set(HEADER_FIELDS) == {"widht"}
