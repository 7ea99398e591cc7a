"""sphtau's HDF5 result file: exact round trips, provenance attributes, refusals."""
import hashlib

import h5py
import numpy as np
import pytest

from sphtau.errors import InputError
from sphtau.io import file_sha256, flatten_attrs, read_result, write_result


def _data(n=1000, seed=1):
    rng = np.random.default_rng(seed)
    tau = rng.exponential(2.0, n)
    tau[3] = np.nan            # a dead particle
    tau[4] = np.inf
    kappa = rng.uniform(2e-4, 2.8, n)
    ids = rng.permutation(n).astype(np.int64) + 1
    return tau, kappa, ids


ATTRS = {
    "sphtau_version": "0.1.0",
    "method": "walk",
    "params": {"order": 5, "rays": 4, "weight_power": 2.0, "companion": True, "threads": None,
               "nested": {"deep": "x"}},
    "input": {"name": "windbin_00004", "sha256": "ab" * 32},
    "timings": {"read_s": 0.25, "tau_s": 1.5},
    "orders": [3, 4, 5],
    "weights": [0.5, 1],
    "flags": [True, False],
    "names": ["a", "bé"],
    "empty": [],
    "big": 2**62,
    "negative_zero": -0.0,
}


def test_round_trip_exact(tmp_path):
    tau, kappa, ids = _data()
    extra = {"tau_ref": tau * 1.01, "rays_used": np.arange(12, dtype=np.int32).reshape(3, 4),
             "labels": np.array(["x", "yy"])}
    p = write_result(tmp_path / "r.h5", tau=tau, kappa=kappa, ids=ids, attrs=ATTRS, extra=extra)
    assert p == tmp_path / "r.h5"
    r = read_result(p)
    np.testing.assert_array_equal(r["tau"], tau)          # NaN and inf positions equal too
    assert r["tau"].dtype == np.float64
    np.testing.assert_array_equal(r["kappa"], kappa)
    np.testing.assert_array_equal(r["ids"], ids)
    assert r["ids"].dtype == np.int64
    assert set(r["extra"]) == set(extra)
    np.testing.assert_array_equal(r["extra"]["tau_ref"], extra["tau_ref"])
    np.testing.assert_array_equal(r["extra"]["rays_used"], extra["rays_used"])
    assert r["extra"]["rays_used"].dtype == np.int32
    assert list(r["extra"]["labels"]) == ["x", "yy"]
    want = {
        "sphtau_version": "0.1.0", "method": "walk",
        "params.order": 5, "params.rays": 4, "params.weight_power": 2.0, "params.companion": True,
        "params.threads": None, "params.nested.deep": "x",
        "input.name": "windbin_00004", "input.sha256": "ab" * 32,
        "timings.read_s": 0.25, "timings.tau_s": 1.5,
        "orders": [3, 4, 5], "weights": [0.5, 1.0], "flags": [True, False], "names": ["a", "bé"], "empty": [],
        "big": 2**62, "negative_zero": -0.0,
    }
    assert r["attrs"] == want
    # the decoded values are plain Python types of the right kind
    for k, v in r["attrs"].items():
        assert type(v) is type(want[k]), k
    assert str(r["attrs"]["negative_zero"]) == "-0.0"


def test_scalar_kappa_and_no_extra(tmp_path):
    tau, _, ids = _data(10)
    r = read_result(write_result(tmp_path / "s.h5", tau=tau, kappa=1.5, ids=ids, attrs={}))
    assert r["kappa"] == 1.5 and isinstance(r["kappa"], float)
    assert r["extra"] == {} and r["attrs"] == {}


def test_readable_by_plain_h5py(tmp_path):
    tau, kappa, ids = _data(20)
    p = write_result(tmp_path / "p.h5", tau=tau, kappa=kappa, ids=ids, attrs={"method": "walk"})
    with h5py.File(p, "r") as f:
        np.testing.assert_array_equal(f["tau"][()], tau)
        assert f["kappa"].attrs["units"] == "cm^2/g"
        assert f.attrs["method"] == "walk"


def test_refuses_overwrite(tmp_path):
    tau, kappa, ids = _data(10)
    p = tmp_path / "r.h5"
    p.write_bytes(b"precious")
    with pytest.raises(FileExistsError, match="refusing to overwrite"):
        write_result(p, tau=tau, kappa=kappa, ids=ids, attrs={})
    assert p.read_bytes() == b"precious"
    write_result(p, tau=tau, kappa=kappa, ids=ids, attrs={"a": 1}, overwrite=True)
    assert read_result(p)["attrs"] == {"a": 1}
    assert [q.name for q in tmp_path.iterdir()] == ["r.h5"]   # no temporary file left


def test_bad_inputs(tmp_path):
    tau, kappa, ids = _data(10)
    p = tmp_path / "x.h5"
    with pytest.raises(InputError, match=r"kappa: expected a scalar or shape \(10,\)"):
        write_result(p, tau=tau, kappa=kappa[:5], ids=ids, attrs={})
    with pytest.raises(InputError, match=r"ids: expected shape \(10,\)"):
        write_result(p, tau=tau, kappa=kappa, ids=ids[:3], attrs={})
    with pytest.raises(InputError, match="ids: expected integers"):
        write_result(p, tau=tau, kappa=kappa, ids=ids.astype(float), attrs={})
    with pytest.raises(InputError, match=r"tau: expected shape \(N,\)"):
        write_result(p, tau=tau.reshape(2, 5), kappa=1.0, ids=ids, attrs={})
    with pytest.raises(InputError, match=r"attrs\['obj'\]: unsupported type"):
        write_result(p, tau=tau, kappa=kappa, ids=ids, attrs={"obj": object()})
    with pytest.raises(InputError, match=r"attrs\['mixed'\]: a list must be"):
        write_result(p, tau=tau, kappa=kappa, ids=ids, attrs={"mixed": [1, "a"]})
    with pytest.raises(InputError, match="occurs twice"):
        write_result(p, tau=tau, kappa=kappa, ids=ids, attrs={"a.b": 1, "a": {"b": 2}})
    with pytest.raises(InputError, match="extra"):
        write_result(p, tau=tau, kappa=kappa, ids=ids, attrs={}, extra={"a/b": tau})
    assert not p.exists()


def test_read_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_result(tmp_path / "nope.h5")
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"not hdf5")
    with pytest.raises(InputError, match="not a readable HDF5 file"):
        read_result(junk)
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f["tau"] = np.zeros(3)
    with pytest.raises(InputError, match="not a sphtau result file"):
        read_result(other)


def test_flatten_attrs():
    assert flatten_attrs({"a": {"b": {"c": 1}}, "d": None}) == {"a.b.c": 1, "d": None}
    with pytest.raises(InputError, match="keys must be non-empty strings"):
        flatten_attrs({1: 2})


def test_file_sha256(tmp_path):
    data = np.random.default_rng(0).bytes(3 * 1024 * 1024 + 17)
    p = tmp_path / "blob"
    p.write_bytes(data)
    want = hashlib.sha256(data).hexdigest()
    assert file_sha256(p) == want
    assert file_sha256(p, chunk_size=1000) == want          # streamed in odd chunks: same digest
    e = tmp_path / "empty"
    e.write_bytes(b"")
    assert file_sha256(e) == hashlib.sha256(b"").hexdigest()


def test_atomic_write_renames_on_success_and_removes_on_failure(tmp_path):
    """The one temporary-file helper behind every writer (results, snapshots, PHANTOM dumps): the target appears
    only complete, an existing target survives a failed write, and no temporary file is left either way."""
    from sphtau.io.atomic import atomic_write

    target = tmp_path / "out.bin"
    with atomic_write(target) as tmp:
        assert tmp.parent == tmp_path and tmp != target
        tmp.write_bytes(b"new")
        assert not target.exists()
    assert target.read_bytes() == b"new"
    for exc in (RuntimeError, KeyboardInterrupt):
        with pytest.raises(exc):
            with atomic_write(target) as tmp:
                tmp.write_bytes(b"half")
                raise exc("interrupted")
        assert target.read_bytes() == b"new"
        assert [q.name for q in tmp_path.iterdir()] == ["out.bin"]


@pytest.mark.parametrize("sig", ["SIGKILL", "SIGTERM"])
def test_atomic_write_removes_temporaries_of_killed_writers(tmp_path, sig):
    """A writer killed mid-write leaves .NAME.PID.tmp behind; the next write to the same target removes the
    temporaries of dead processes, and only those (a live writer's, and other targets', stay)."""
    import os
    import signal
    import subprocess
    import sys

    from sphtau.io.atomic import atomic_write

    target = tmp_path / "out.h5"
    code = ("import os, sys, time; from sphtau.io.atomic import atomic_write\n"
            "with atomic_write(sys.argv[1]) as tmp:\n"
            "    tmp.write_bytes(b'half'); print(tmp, flush=True); time.sleep(60)\n")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in [os.path.dirname(os.path.dirname(
        os.path.abspath(__import__("sphtau").__file__))), os.environ.get("PYTHONPATH", "")] if p))
    killed = subprocess.Popen([sys.executable, "-c", code, str(target)], stdout=subprocess.PIPE, text=True, env=env)
    stale = killed.stdout.readline().strip()
    assert stale.endswith(f".out.h5.{killed.pid}.tmp")
    killed.send_signal(getattr(signal, sig))
    killed.wait(timeout=60)
    killed.stdout.close()
    assert os.path.exists(stale)                            # what the kill leaves
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        live_tmp = tmp_path / f".out.h5.{live.pid}.tmp"
        live_tmp.write_bytes(b"being written")
        other = tmp_path / f".other.h5.{killed.pid}.tmp"
        other.write_bytes(b"another target")
        with atomic_write(target) as tmp:
            tmp.write_bytes(b"new")
        assert target.read_bytes() == b"new"
        assert not os.path.exists(stale) and live_tmp.exists() and other.exists()
    finally:
        live.kill()
        live.wait()
