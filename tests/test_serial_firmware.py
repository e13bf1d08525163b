"""The reference firmware's encoder (docs/firmware/bioai2d_frame.h), compiled on the host, sends exactly
the bytes bioai2d's own encoder does, and bioai2d decodes them back to the values it was given."""

from __future__ import annotations

import binascii
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from bioai2d.serialproto import SEQ_MOD, FrameParser, Samples, encode_frame, value_range

REPO = Path(__file__).resolve().parent.parent
HEADER = REPO / "docs" / "firmware" / "bioai2d_frame.h"
CC = shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")

HARNESS = r"""
#include <stdio.h>
#include <stdlib.h>
#include "bioai2d_frame.h"
/* stdin: "crc" LEN BYTES... | "frame" SEQ N CH FORMAT VALUES...; stdout: hex of the result */
int main(void) {
    char what[8];
    static int32_t values[4096];
    static uint8_t buf[8192], body[BIOAI2D_MAX_FRAME], wire[BIOAI2D_WIRE_SIZE(BIOAI2D_MAX_FRAME)];
    while (scanf("%7s", what) == 1) {
        if (what[0] == 'c') {
            unsigned long len, i; unsigned v;
            if (scanf("%lu", &len) != 1) return 2;
            for (i = 0; i < len; i++) { if (scanf("%u", &v) != 1) return 2; buf[i] = (uint8_t)v; }
            printf("%08lx\n", (unsigned long)bioai2d_crc32(buf, len));
        } else {
            unsigned long seq; unsigned n, ch, fmt, i; long v; size_t len, out, j;
            if (scanf("%lu %u %u %u", &seq, &n, &ch, &fmt) != 4) return 2;
            for (i = 0; i < n * ch; i++) { if (scanf("%ld", &v) != 1) return 2; values[i] = (int32_t)v; }
            len = bioai2d_frame(body, (uint32_t)seq, values, (uint8_t)n, (uint8_t)ch, (uint8_t)fmt);
            out = bioai2d_cobs(wire, body, len);
            for (j = 0; j < out; j++) printf("%02x", wire[j]);
            printf("\n");
        }
    }
    return 0;
}
"""


@pytest.fixture(scope="module")
def firmware(tmp_path_factory):
    if CC is None:
        pytest.skip("no C compiler on this machine")
    d = tmp_path_factory.mktemp("fw")
    src = d / "harness.c"
    src.write_text(HARNESS)
    exe = d / "harness"
    r = subprocess.run([CC, "-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", f"-I{HEADER.parent}", str(src),
                        "-o", str(exe)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr

    def run(lines: list[str]) -> list[str]:
        out = subprocess.run([str(exe)], input="\n".join(lines) + "\n", capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, out.stderr
        return out.stdout.split()

    return run


def test_firmware_crc32_is_zlibs(firmware):
    rng = np.random.default_rng(0)
    blobs = [b"123456789", b"", bytes(300)] + [rng.integers(0, 256, int(rng.integers(1, 600))).astype(np.uint8).tobytes()
                                             for _ in range(50)]
    got = firmware([f"crc {len(b)} " + " ".join(map(str, b)) for b in blobs])
    assert got[0] == "cbf43926"
    assert got == [f"{binascii.crc32(b) & 0xFFFFFFFF:08x}" for b in blobs]


def test_firmware_frames_are_byte_identical_and_decode_to_their_values(firmware):
    rng = np.random.default_rng(1)
    cases = []
    for fmt in (2, 3, 4):
        lo, hi = value_range(fmt)
        for n in (1, 10, 63, 255 if fmt == 2 else 127):
            vals = rng.integers(lo, hi + 1, (n, 4))
            if n == 63:
                vals[:] = 0  # long zero runs: COBS code bytes everywhere
            cases.append((int(rng.integers(0, SEQ_MOD)), vals, fmt))
    cases.append((SEQ_MOD - 1, np.array([[1, -2, 3, -4]]), 2))
    # No zero byte in the values at all: 254-byte COBS runs (code 0xFF), one ending the frame's values.
    lo_b, hi_b = rng.integers(1, 256, (200, 4)), rng.integers(1, 128, (200, 4))
    cases.append((0x01010101, (hi_b << 8) | lo_b, 2))
    lines = [f"frame {seq} {v.shape[0]} 4 {fmt} " + " ".join(map(str, v.ravel())) for seq, v, fmt in cases]
    wires = [bytes.fromhex(h) for h in firmware(lines)]
    for (seq, vals, fmt), wire in zip(cases, wires):
        assert wire == encode_frame(seq, vals, fmt)
        items = FrameParser().feed(b"\x00" + wire)
        assert len(items) == 1 and isinstance(items[0], Samples)
        assert items[0].seq == seq and np.array_equal(items[0].raw, vals)
