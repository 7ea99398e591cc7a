"""Damaged and foreign files given as PHANTOM dumps (issue 17, item 7): truncations, damaged record markers, trailing
bytes, two dumps in one file, impossible values, other formats. Each is one InputError from ``read_phantom`` and a
one-line exit 2 from ``sphtau tau`` and ``sphtau sim info``, never an internal error or a silent read. What cannot
be caught (bytes changed inside float data that stay finite and possible) is documented in sphtau.io.phantom."""
import os
import struct

import numpy as np
import pytest

from sphtau import cli
from sphtau.errors import InputError
from sphtau.io import read_phantom
from sphtau.io.phantom import check_records

DATA = os.path.join(os.path.dirname(__file__), "data")
DUMP = os.path.join(DATA, "windbin_00004")


@pytest.fixture(scope="module")
def good():
    with open(DUMP, "rb") as f:
        data = f.read()
    return data


def _markers(data):
    """Offsets of the record start markers."""
    out, pos = [], 0
    while pos < len(data):
        out.append(pos)
        (n,) = struct.unpack("<i", data[pos:pos + 4])
        pos += n + 8
    return out


def _cases(data):
    marks = _markers(data)
    mid = marks[len(marks) // 2]
    rng = np.random.default_rng(0)
    flipped = bytearray(data)
    flipped[mid] ^= 0x40                                                    # a record's length marker
    end_flip = bytearray(data)
    end_flip[marks[3] - 2] ^= 0x01                                          # the end marker of record 2
    big = struct.unpack("<i", data[mid:mid + 4])[0]
    garbage_over_marker = bytearray(data)
    garbage_over_marker[mid - 100:mid + 100] = rng.integers(0, 256, 200, dtype=np.uint8).tobytes()
    tdust = read_phantom(DUMP).column("Tdust")
    neg = bytearray(data)
    for dtype in (np.float64, np.float32):
        at = data.find(np.asarray(tdust[:4], dtype=dtype).tobytes())
        if at >= 0:
            neg[at:at + np.dtype(dtype).itemsize] = np.asarray(-500.0, dtype=dtype).tobytes()
            break
    assert at >= 0, "the Tdust column was not found in the dump's bytes"
    return {
        "empty": b"",
        "three bytes": data[:3],
        "header only": data[:marks[1]],
        "truncated by half": data[:len(data) // 2],
        "truncated by one byte": data[:-1],
        "truncated inside a marker": data[:mid + 2],
        "appended garbage": data + rng.integers(0, 256, 200, dtype=np.uint8).tobytes(),
        "appended three bytes": data + b"\x00\x01\x02",
        "two dumps concatenated": data + data,
        "flipped length marker": bytes(flipped),
        "flipped end marker": bytes(end_flip),
        "random bytes over a record boundary": bytes(garbage_over_marker),
        "negative Tdust": bytes(neg),
        "text": b"this is not a dump\n" * 20,
        "random bytes": rng.integers(0, 256, 5000, dtype=np.uint8).tobytes(),
        "hdf5 signature": b"\x89HDF\r\n\x1a\n" + b"\x00" * 100,
        "big record length": data[:mid] + struct.pack("<i", big * 1000) + data[mid + 4:],
    }


CASES = ["empty", "three bytes", "header only", "truncated by half", "truncated by one byte",
         "truncated inside a marker", "appended garbage", "appended three bytes", "two dumps concatenated",
         "flipped length marker", "flipped end marker", "random bytes over a record boundary", "negative Tdust",
         "text", "random bytes", "hdf5 signature", "big record length"]


@pytest.fixture(scope="module")
def files(good, tmp_path_factory):
    d = tmp_path_factory.mktemp("dumps")
    out = {}
    for name, data in _cases(good).items():
        p = d / name.replace(" ", "_")
        p.write_bytes(data)
        out[name] = p
    return out


def test_the_good_dump_passes_the_record_walk():
    assert check_records(__import__("pathlib").Path(DUMP)) > 10


@pytest.mark.parametrize("case", CASES)
def test_damaged_dump_is_one_input_error(files, case):
    path = files[case]
    with pytest.raises(InputError) as exc:
        read_phantom(path)
    msg = str(exc.value)
    assert "\n" not in msg and path.name in msg, msg


@pytest.mark.parametrize("case", ["truncated by one byte", "appended garbage", "two dumps concatenated",
                                  "negative Tdust", "text", "empty"])
def test_damaged_dump_exits_2_with_one_line(files, case, tmp_path, capsys):
    path = files[case]
    for argv in (["tau", str(path), "--kappa", "1", "-o", str(tmp_path / "t.h5")], ["sim", "info", str(path)]):
        capsys.readouterr()
        assert cli.main(argv) == 2, (case, argv)
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) >= 1 and err[-1].startswith("sphtau: error:"), err
        assert not any("internal error" in line for line in err)


def test_what_is_named(files):
    def msg(case):
        with pytest.raises(InputError) as exc:
            read_phantom(files[case])
        return str(exc.value)
    assert "two dumps concatenated" in msg("two dumps concatenated")
    assert "trailing bytes" in msg("appended garbage")
    assert "Tdust = -500" in msg("negative Tdust")
    assert "different length marker" in msg("flipped end marker")
