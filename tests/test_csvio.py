"""The CSV interchange format: round trips, every user mistake, and a full-size file."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from bioai2d import csvio
from bioai2d.csvio import CsvRecording, read_csv, write_csv
from bioai2d.errors import InputError, UserError


def bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64).view(np.int64)


def write(tmp_path: Path, text: str | bytes, name: str = "rec.csv") -> Path:
    p = tmp_path / name
    if isinstance(text, bytes):
        p.write_bytes(text)
    else:
        p.write_bytes(text.encode("utf-8"))
    return p


def rows(n: int, rate: float = 1000.0, decimals: int = 6, t0: float = 0.0) -> str:
    return "".join(f"{t0 + i / rate:.{decimals}f},{i},{-i},{0.5 * i},{2.0}\n" for i in range(n))


# ------------------------------------------------------------------ round trips


def test_round_trip_is_bit_exact(tmp_path: Path) -> None:
    rng = np.random.default_rng(7)
    data = rng.normal(size=(500, 4)) * 10.0 ** rng.integers(-30, 30, size=(500, 4))
    data[0] = [-0.0, 5e-324, 1.7976931348623157e308, -1e-300]
    p = write_csv(tmp_path / "sub" / "r.csv", data, 10000.0, t0=-0.125, comments=["made by a test", "two\nlines"])
    rec = read_csv(p)
    assert isinstance(rec, CsvRecording)
    assert rec.path == p
    assert np.array_equal(bits(rec.data), bits(data))
    assert rec.data.dtype == np.float64 and rec.data.shape == (500, 4) and rec.data.flags.c_contiguous
    assert rec.rate == 10000.0
    assert rec.t0 == -0.125
    assert rec.extra_columns == ()
    lines = p.read_text().splitlines()
    assert lines[:4] == ["# made by a test", "# two", "# lines", "t,v1,v2,v3,v4"]
    assert rec.header_line == 4 and rec.first_line == 5
    assert rec.n == 500 and rec.duration == pytest.approx(0.05)
    assert np.allclose(rec.times()[[0, -1]], [-0.125, -0.125 + 499 / 10000.0])


@pytest.mark.parametrize("rate", [1.0, 0.5, 250.0, 1000.0, 10000.0, 44100.0, 12345.678, 1e6])
def test_rate_reads_back_exactly(tmp_path: Path, rate: float) -> None:
    data = np.zeros((1000, 4))
    assert read_csv(write_csv(tmp_path / "r.csv", data, rate)).rate == rate


@pytest.mark.parametrize("rate,decimals", [(10000.0, 6), (44100.0, 6), (1000.0, 3), (20000.0, 7), (48000.0, 9)])
def test_rate_from_fixed_decimals_is_rounded_sensibly(tmp_path: Path, rate: float, decimals: int) -> None:
    # 44.1 kHz with 6 decimals: printed steps jitter between 22 and 23 us, still uniform.
    rec = read_csv(write_csv(tmp_path / "r.csv", np.ones((5000, 4)), rate, decimals=decimals))
    assert rec.rate == rate


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    data=arrays(np.float64, st.tuples(st.integers(2, 40), st.just(4)),
                elements=st.floats(allow_nan=False, allow_infinity=False, width=64)),
    rate=st.integers(1, 10**8).map(lambda k: k / 1000),
    t0=st.floats(-100.0, 100.0, allow_nan=False),
)
def test_round_trip_hypothesis(tmp_path: Path, data: np.ndarray, rate: float, t0: float) -> None:
    rec = read_csv(write_csv(tmp_path / "h.csv", data, rate, t0=t0))
    assert np.array_equal(bits(rec.data), bits(data))
    assert rec.t0 == t0
    assert rec.rate == rate


def test_comments_blank_lines_crlf_bom_extra_columns(tmp_path: Path) -> None:
    text = (
        "\ufeff# scope export\r\n"
        "\r\n"
        '"T", "V1",v2,V3 ,v4,label,trigger\r\n'
        "0.000,1,2,3,4,a,x\r\n"
        "   # a comment between rows\r\n"
        "\r\n"
        "  0.001 , 5, 6, 7, 8 ,b,\r\n"
        "0.002,9,10,11,12,c c,y\r\n"
    )
    rec = read_csv(write(tmp_path, text))
    assert rec.extra_columns == ("label", "trigger")
    assert rec.header_line == 3 and rec.first_line == 4
    assert rec.rate == 1000.0 and rec.t0 == 0.0
    assert rec.data.tolist() == [[1, 2, 3, 4], [5, 6, 7, 8], [9, 10, 11, 12]]


def test_scientific_notation_time(tmp_path: Path) -> None:
    text = "t,v1,v2,v3,v4\n" + "".join(
        f"{-5e-4 + i * 1e-6:.6E},{i * 1e-3:.6E},0,0,0\n" for i in range(1000)
    )
    rec = read_csv(write(tmp_path, text))
    assert rec.rate == 1e6
    assert rec.t0 == -5e-4
    assert rec.data[999, 0] == pytest.approx(0.999)


def test_large_file_uses_the_fast_path(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    n = 600_000  # 60 s at 10 kHz
    rng = np.random.default_rng(1)
    data = np.round(rng.normal(scale=0.05, size=(n, 4)), 6)
    p = write_csv(tmp_path / "big.csv", data, 10000.0, decimals=6)

    def no_scan(*_a, **_k):  # the line-by-line scan is only for files with errors
        raise AssertionError("slow path used for a valid file")

    monkeypatch.setattr(csvio, "_scan_rows", no_scan)
    rec = read_csv(p)
    assert rec.data.shape == (n, 4)
    assert rec.rate == 10000.0
    assert rec.duration == 60.0
    assert np.allclose(rec.data, data, rtol=0, atol=1e-12)


def test_large_file_error_names_the_line(tmp_path: Path) -> None:
    text = "t,v1,v2,v3,v4\n" + rows(200_000, rate=10000.0)
    lines = text.splitlines(keepends=True)
    lines[150_001] = "15.000000,1,2,x,4\n"  # file line 150002
    rec = write(tmp_path, "".join(lines))
    with pytest.raises(InputError, match=r"rec\.csv:150002: v3 is not a number: 'x'"):
        read_csv(rec)


# -------------------------------------------------------------------- mistakes


def check(err: pytest.ExceptionInfo[InputError], path: Path, line: int, *parts: str) -> None:
    msg = str(err.value)
    assert len(err.value.problems) == 1
    prob = err.value.problems[0]
    assert prob.file == str(path)
    assert prob.line == line, msg
    assert msg.startswith(f"{path}:{line}: " if line else f"{path}: "), msg
    assert "\n" not in msg
    for part in parts:
        assert part in msg, msg


H = "t,v1,v2,v3,v4\n"

CASES = {
    # name: (file text, line, message parts)
    "empty": ("", 0, ["empty file"]),
    "only comments": ("# a\n\n# b\n", 0, ["no header"]),
    "missing header": ("0,1,2,3,4\n0.001,1,2,3,4\n", 1, ["missing header", "t,v1,v2,v3,v4", "0,1,2,3,4"]),
    "wrong order": ("# c\nt,v2,v1,v3,v4\n" + rows(3), 2, ["wrong header", "in that order", "t,v2,v1,v3,v4"]),
    "too few columns": ("t,v1,v2\n0,1,2\n", 1, ["wrong header", "'t,v1,v2'"]),
    "semicolons": ("t;v1;v2;v3;v4\n0;1;2;3;4\n", 1, ["wrong header", "separated by commas"]),
    "empty extra name": ("t,v1,v2,v3,v4,\n0,1,2,3,4,\n", 1, ["column 6", "empty name"]),
    "duplicate extra": ("t,v1,v2,v3,v4,v1\n0,1,2,3,4,5\n", 1, ["column 6", "duplicate"]),
    "no rows": ("# c\n" + H + "\n# only a comment\n", 2, ["no data rows"]),
    "one row": (H + "# c\n0,1,2,3,4\n", 3, ["only one data row", "sample rate"]),
    "too few fields": (H + rows(3) + "# c\n\n0.003,1,2,3\n", 7, ["4 field(s), expected 5"]),
    "too many fields": (H + rows(2) + "0.002,1,2,3,4,5\n", 4, ["6 field(s), expected 5"]),
    "extra missing": ("t,v1,v2,v3,v4,label\n0,1,2,3,4,a\n0.001,1,2,3,4\n", 3, ["5 field(s), expected 6"]),
    "not a number": (H + rows(4) + "0.004,1,2,abc,4\n", 6, ["v3 is not a number", "'abc'"]),
    "t not a number": (H + rows(2) + "t,v1,v2,v3,v4\n", 4, ["t is not a number", "'t'"]),
    "empty field": (H + "0,1,,3,4\n", 2, ["v2 is empty"]),
    "nan": ("# x\n" + H + rows(5) + "0.005,1,2,3,nan\n", 8, ["v4 is not finite", "'nan'"]),
    "inf": (H + "0,inf,2,3,4\n" + rows(3, t0=1), 2, ["v1 is not finite"]),
    "inline comment": (H + "0,1,2,3,4 # note\n0.001,1,2,3,4\n", 2, ["v4 is not a number"]),
    "t repeats": (H + rows(3) + "0.002,1,2,3,4\n", 5, ["t does not increase", "on line 4", "enough decimals"]),
    "t decreases": (H + "0.5,1,2,3,4\n0.4,1,2,3,4\n", 3, ["t does not increase", "t=0.4 after t=0.5 on line 2"]),
    "gap": (H + rows(5) + "\n# gap\n" + rows(5, t0=0.006), 9,
            ["t is not uniform", "step 0.002 s from line 6", "expected 0.001 s"]),
    "jitter": (H + rows(5, rate=10000.0) + "0.000512,1,2,3,4\n0.0006,1,2,3,4\n", 7,
               ["not uniform", "step 0.000112 s", "expected 0.0001"]),
    "gap at 3 decimals": (H + "0.000,1,1,1,1\n0.001,1,1,1,1\n0.003,1,1,1,1\n0.004,1,1,1,1\n", 4,
                          ["not uniform", "step 0.002 s"]),
    "crlf": ((H + rows(3) + "0.003,1,2\n").replace("\n", "\r\n"), 5, ["3 field(s)"]),
    "nul byte": (b"t,v1,v2,v3,v4\n0,1,2,3,4\n\x00\x01\x02\n", 3, ["binary"]),
    "latin-1": ("t,v1,v2,v3,v4\n# caf\u00e9\n".encode("latin-1"), 2, ["not UTF-8", "0xe9"]),
    "utf-16": ("t,v1,v2,v3,v4\n".encode("utf-16"), 1, ["UTF-16"]),
}


@pytest.mark.parametrize("name", list(CASES))
def test_mistake_is_one_located_input_error(tmp_path: Path, name: str) -> None:
    text, line, parts = CASES[name]
    p = write(tmp_path, text, name="bad file.csv")
    with pytest.raises(InputError) as err:
        read_csv(p)
    check(err, p, line, *parts)


def test_missing_file(tmp_path: Path) -> None:
    p = tmp_path / "nope.csv"
    with pytest.raises(InputError) as err:
        read_csv(p)
    check(err, p, 0, "no such file")


def test_directory(tmp_path: Path) -> None:
    with pytest.raises(InputError) as err:
        read_csv(tmp_path)
    check(err, tmp_path, 0, "is a directory")


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root reads any file")
def test_unreadable_file_real(tmp_path: Path) -> None:
    p = write(tmp_path, H + rows(3))
    p.chmod(0)
    try:
        with pytest.raises(InputError) as err:
            read_csv(p)
        check(err, p, 0, "permission denied")
    finally:
        p.chmod(0o644)


def test_unreadable_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    p = write(tmp_path, H + rows(3))

    def denied(self: Path) -> bytes:
        raise PermissionError(13, "Permission denied", str(self))

    monkeypatch.setattr(Path, "read_bytes", denied)
    with pytest.raises(InputError) as err:
        read_csv(p)
    check(err, p, 0, "permission denied")


def test_long_lines_are_shortened_in_messages(tmp_path: Path) -> None:
    p = write(tmp_path, "x" * 5000 + "\n")
    with pytest.raises(InputError) as err:
        read_csv(p)
    assert len(str(err.value)) < 200 + len(str(p))


# ---------------------------------------------------------------------- writer


@pytest.mark.parametrize("data,rate,t0", [
    (np.zeros((3, 3)), 1000.0, 0.0),
    (np.zeros(4), 1000.0, 0.0),
    (np.array([[0, 1, 2, np.nan]]), 1000.0, 0.0),
    (np.zeros((3, 4)), 0.0, 0.0),
    (np.zeros((3, 4)), -5.0, 0.0),
    (np.zeros((3, 4)), float("inf"), 0.0),
    (np.zeros((3, 4)), 1000.0, float("nan")),
])
def test_write_refuses_bad_arguments(tmp_path: Path, data: np.ndarray, rate: float, t0: float) -> None:
    p = tmp_path / "w.csv"
    with pytest.raises(ValueError):
        write_csv(p, data, rate, t0=t0)
    assert not p.exists()


def test_write_replaces_atomically_and_reports_unwritable(tmp_path: Path) -> None:
    p = tmp_path / "w.csv"
    p.write_text("old")
    write_csv(p, np.ones((2, 4)), 100.0)
    assert p.read_text().startswith("t,v1,v2,v3,v4\n0.0,1.0,1.0,1.0,1.0\n0.01,")
    assert [q.name for q in tmp_path.iterdir()] == ["w.csv"]  # no temporary left behind
    with pytest.raises(UserError, match="cannot write"):
        write_csv(tmp_path / "w.csv" / "x.csv", np.ones((2, 4)), 100.0)
