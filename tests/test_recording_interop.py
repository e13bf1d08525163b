"""The native format is plain MCAP: the official reader (the ``mcap`` package) opens it."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest

from bioai2d.messages import Touch
from bioai2d.recording import RecordingWriter, write_recording
from bioai2d.recording import format as fmt

mcap_reader = pytest.importorskip("mcap.reader")
mcap_stream = pytest.importorskip("mcap.stream_reader")


def test_official_reader_decodes_samples_events_and_annotations(tmp_path: Path) -> None:
    data = np.random.default_rng(2).normal(size=(2500, 4))
    path = write_recording(tmp_path / "r.mcap", data, 10000.0, {"pad": "A"}, pulses=np.array([[0.01, 1, 2, 3.0]]),
                           events=[Touch(42, 10000.0, x=1.0, y=2.0)])
    with open(path, "rb") as f:
        reader = mcap_reader.make_reader(f)  # the seeking reader: uses our summary and chunk index
        summary = reader.get_summary()
        assert {c.topic for c in summary.channels.values()} == {"/samples", "/event/touch", "/annotation/pulse"}
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert fmt.parse_header_entries(meta["bioai2d.recording"])[:3] == (10000.0, 4, {"pad": "A"})
        blocks, others = [], {}
        for schema, channel, msg in reader.iter_messages():
            if channel.topic == "/samples":
                # The documented CDR layout, decoded by hand: 36-byte head, then float64 rows.
                _enc, index, _gap, rate, ch, count = struct.unpack_from("<4sQQdII", msg.data)
                assert schema.name == "bioai2d_msgs/msg/SampleBlock" and schema.encoding == "ros2msg"
                assert msg.log_time == round(index / rate * 1e9)
                blocks.append(np.frombuffer(msg.data, "<f8", count, 36).reshape(-1, ch))
            else:
                others[channel.topic] = json.loads(msg.data)
    assert np.array_equal(np.concatenate(blocks), data)
    assert others["/event/touch"]["x"] == 1.0 and others["/annotation/pulse"]["force"] == 3.0


def test_official_stream_reader_validates_every_crc(tmp_path: Path) -> None:
    w = RecordingWriter(tmp_path / "c.mcap", 1000.0, chunk_seconds=0.01)
    for k in range(20):
        w.append(np.full((7, 4), float(k)))
        w.annotate("label", t_start=k / 100, t_end=k / 100, text=f"n{k}")
    w.close()
    with open(tmp_path / "c.mcap", "rb") as f:
        kinds = [type(r).__name__ for r in mcap_stream.StreamReader(f, validate_crcs=True).records]
    assert kinds.count("Message") == 40 and kinds[-1] == "Footer" and "DataEnd" in kinds
