"""The stdlib PNG writer that bench and eval figures use: a real PNG, read back pixel for pixel."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from bioai2d.png import read_png, write_png


@settings(max_examples=25, deadline=None)
@given(h=st.integers(1, 40), w=st.integers(1, 40), seed=st.integers(0, 2**31))
def test_round_trip(tmp_path_factory, h, w, seed):
    img = np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)
    path = write_png(tmp_path_factory.mktemp("png") / "a.png", img)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert np.array_equal(read_png(path), img)


def test_a_flipped_byte_fails_the_crc(tmp_path):
    path = write_png(tmp_path / "a.png", np.zeros((4, 4, 3), dtype=np.uint8))
    data = bytearray(path.read_bytes())
    data[20] ^= 0xFF  # inside IHDR
    path.write_bytes(bytes(data))
    try:
        read_png(path)
    except ValueError as exc:
        assert "CRC" in str(exc)
    else:
        raise AssertionError("a corrupted PNG was accepted")
