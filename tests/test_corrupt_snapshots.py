"""Damaged and foreign files given as sphtau snapshots: every one is a one-line InputError from read_snapshot
("<path>: not a readable sphtau snapshot (<reason>)") and exit status 2 from ``sphtau sim info``, never an
internal error."""
import json

import h5py
import numpy as np
import pytest

from sphtau import cli
from sphtau.errors import InputError
from sphtau.sim import GasState, HydroParams, Simulation, SinkState, read_snapshot, write_snapshot
from sphtau.sim.setups import fcc_lattice

UNREADABLE = "not a readable sphtau snapshot"


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    """A small but complete snapshot (gas, two sinks, aux) and its bytes."""
    x = fcc_lattice((-1, -1, -1), (3, 3, 3), 2 / 3)
    gas = GasState(x, np.zeros_like(x), 0.1, 1e-3, 0.5)
    sinks = SinkState([[0, 0, 0], [0.5, 0, 0]], [[0, 0, 0], [0, 1, 0]], [1.0, 0.1], racc=[0.1, 0.0])
    sim = Simulation(gas, sinks, HydroParams())
    sim.initialise()
    sim.aux["tau"] = np.linspace(0, 1, gas.n)
    path = write_snapshot(sim, tmp_path_factory.mktemp("good") / "s.h5", config={"run": {"tmax": 1.0}})
    read_snapshot(path)
    return path, path.read_bytes()


def _check(path, capsys):
    """read_snapshot raises a one-line InputError naming the file; `sphtau sim info` exits 2 with one line."""
    with pytest.raises(InputError) as exc:
        read_snapshot(path)
    msg = str(exc.value)
    assert msg.startswith(f"{path}: ") and "\n" not in msg, msg
    capsys.readouterr()
    assert cli.main(["sim", "info", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("sphtau: error: ") and err.count("\n") == 1 and "internal error" not in err, err
    return msg


@pytest.mark.parametrize("frac", [0.0, 0.001, 0.01, 0.1, 0.25, 0.5, 0.75, 0.9, 0.99, 0.999])
def test_truncated_snapshot(good, tmp_path, capsys, frac):
    src, data = good
    n = int(len(data) * frac) if frac else 0
    n = min(n, len(data) - 1)
    p = tmp_path / "t.h5"
    p.write_bytes(data[:n])
    assert UNREADABLE in _check(p, capsys)


@pytest.mark.parametrize("n_extra", [1, 7, 4096])
def test_trailing_garbage(good, tmp_path, capsys, n_extra):
    src, data = good
    p = tmp_path / "g.h5"
    p.write_bytes(data + bytes(range(256)) * (n_extra // 256) + b"\xab" * (n_extra % 256))
    msg = _check(p, capsys)
    assert UNREADABLE in msg and "after the end of the HDF5 data" in msg


@pytest.mark.parametrize("offset", [0, 3, 8, 13, 40, 100, 200, 849])
def test_flipped_bytes_in_the_file_structure(good, tmp_path, capsys, offset):
    """Flips in the superblock and the root group's header: the file cannot be read."""
    src, data = good
    b = bytearray(data)
    b[offset] ^= 0xFF
    p = tmp_path / "f.h5"
    p.write_bytes(bytes(b))
    assert UNREADABLE in _check(p, capsys)


def test_flipped_bytes_anywhere_give_a_clean_answer(good, tmp_path, capsys):
    """A flip anywhere (a sweep over the file) is either harmless (the file reads) or a clean InputError; never
    another exception, and `sphtau sim info` never reports an internal error."""
    src, data = good
    step = max(len(data) // 400, 1)
    clean = errors = 0
    p = tmp_path / "f.h5"
    for off in range(0, len(data), step):
        b = bytearray(data)
        b[off] ^= 0x5A
        p.write_bytes(bytes(b))
        try:
            read_snapshot(p)
            clean += 1
        except InputError as exc:
            assert str(exc).startswith(f"{p}: ") and "\n" not in str(exc)
            errors += 1
    assert errors > 0 and clean + errors == len(range(0, len(data), step))
    for off in (0, 64, len(data) // 3):      # the command line on a few of them
        b = bytearray(data)
        b[off] ^= 0x5A
        p.write_bytes(bytes(b))
        capsys.readouterr()
        assert cli.main(["sim", "info", str(p)]) in (0, 2)
        assert "internal error" not in capsys.readouterr().err


@pytest.mark.parametrize("content", [b"", b"hello, this is text\n" * 10, bytes(np.random.default_rng(1).integers(
    0, 256, 5000, dtype=np.uint8)), b"\x89HDF\r\n\x1a\n"])
def test_not_hdf5_at_all(tmp_path, capsys, content):
    p = tmp_path / "x.h5"
    p.write_bytes(content)
    assert UNREADABLE in _check(p, capsys)


def test_phantom_dump_given_as_snapshot(capsys):
    from pathlib import Path

    dump = Path(__file__).parent / "data" / "hydro32_00020"
    assert dump.exists()
    with pytest.raises(InputError, match="not an HDF5 file"):
        read_snapshot(dump)
    assert cli.main(["sim", "info", str(dump)]) == 0           # sim info summarises a PHANTOM dump (issue 16)
    assert "PHANTOM dump" in capsys.readouterr().out


def test_directory_given_as_snapshot(tmp_path, capsys):
    assert UNREADABLE in _check(tmp_path, capsys)


def _edit(src, tmp_path, fn):
    p = tmp_path / "e.h5"
    p.write_bytes(src.read_bytes())
    with h5py.File(p, "a") as f:
        fn(f)
    return p


@pytest.mark.parametrize("edit, reason", [
    (lambda f: f.attrs.__setitem__("params", "{not json"), "JSONDecodeError"),
    (lambda f: f.attrs.__setitem__("params", json.dumps({"gamma": 1.4, "nope": 1})), "unknown parameter"),
    (lambda f: f.attrs.__setitem__("box", "[]"), "TypeError"),
    (lambda f: f.attrs.__setitem__("setup", "[1, 2]"), "not a JSON object"),
    (lambda f: f.attrs.__delitem__("time"), "missing attribute time"),
    (lambda f: f.attrs.__setitem__("format", "something-else"), "format attribute"),
    (lambda f: f.attrs.__delitem__("format"), "format attribute None"),
    (lambda f: f["gas"].__delitem__("u"), "missing dataset gas/u"),
    (lambda f: f["sinks"].__delitem__("m"), "missing dataset sinks/m"),
    (lambda f: f.__delitem__("sinks"), "no group /sinks"),
    (lambda f: (f["gas"].__delitem__("v"), f["gas"].create_dataset("v", data=np.zeros((3, 2)))), "gas/v has shape"),
    (lambda f: (f["gas"].__delitem__("h"), f["gas"].create_dataset("h", data=np.zeros(2))), "gas/h has shape"),
    (lambda f: (f["gas"].__delitem__("m"), f["gas"].create_dataset("m", data=np.array([b"x"] * f["gas/x"].shape[0]))),
     "gas/m has shape"),
])
def test_damaged_content(good, tmp_path, capsys, edit, reason):
    p = _edit(good[0], tmp_path, edit)
    msg = _check(p, capsys)
    assert UNREADABLE in msg and reason in msg, msg


def test_other_hdf5_file(tmp_path, capsys):
    p = tmp_path / "other.h5"
    with h5py.File(p, "w") as f:
        f["data"] = np.arange(10)
    assert "format attribute None" in _check(p, capsys)
