"""sphtau's HDF5 results file (h5py).

Layout
------
``/tau``   (N,) float64, dimensionless optical depth per particle, in dump order (NaN for dead particles)
``/kappa`` (N,) or scalar float64, the opacity used [cm^2/g]
``/ids``   (N,) int64, particle identities (PHANTOM ``iorig``) in the same order
``/extra/<name>`` optional further arrays, stored as given
root attributes: provenance (sphtau version, method, parameters, input file and sha256, timings, ...).

Attribute values may be str, int, float, bool, None, or lists/tuples of one of str/int/float/bool. Nested dicts are
flattened with '.' keys (``{"params": {"order": 5}}`` -> ``"params.order"``) and ``read_result`` returns them
flat. None is stored as an HDF5 empty (null-dataspace) attribute and read back as None, so the round trip is exact;
lists and tuples come back as lists.
"""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from ..errors import InputError
from .atomic import atomic_write

FORMAT_NAME = "sphtau-result"   # value of the /tau dataset's 'format' attribute, identifying our files
FORMAT_VERSION = 1
SHA256_CHUNK = 1 << 20          # bytes read at a time by file_sha256


def file_sha256(path, chunk_size: int = SHA256_CHUNK) -> str:
    """Hex SHA-256 of a file, read in ``chunk_size``-byte pieces."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(chunk_size), b""):
            h.update(block)
    return h.hexdigest()


def flatten_attrs(attrs: dict, prefix: str = "") -> dict:
    """Flatten nested dicts to '.'-joined keys; InputError on a duplicate or non-string key."""
    out: dict = {}
    for k, v in attrs.items():
        if not isinstance(k, str) or not k:
            raise InputError(f"attrs: keys must be non-empty strings, got {k!r}")
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            sub = flatten_attrs(v, key + ".")
            clash = set(sub) & set(out)
        else:
            sub = {key: v}
            clash = set(sub) & set(out)
        if clash:
            raise InputError(f"attrs: key {sorted(clash)[0]!r} occurs twice after flattening nested dicts")
        out.update(sub)
    return out


def _encode(key: str, v):
    import h5py

    if v is None:
        return h5py.Empty("f8")
    if isinstance(v, (bool, np.bool_)):
        return np.bool_(v)
    if isinstance(v, (int, np.integer)):
        return np.int64(v)
    if isinstance(v, (float, np.floating)):
        return np.float64(v)
    if isinstance(v, str):
        return v
    if isinstance(v, Path):
        return str(v)
    if isinstance(v, (list, tuple)):
        if not v:
            return np.zeros(0, dtype=np.float64)
        if all(isinstance(x, str) for x in v):
            return np.array(v, dtype=h5py.string_dtype())
        if all(isinstance(x, (bool, np.bool_)) for x in v):
            return np.array(v, dtype=np.bool_)
        if all(isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_)) for x in v):
            return np.array(v, dtype=np.int64)
        if all(isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, (bool, np.bool_))
               for x in v):
            return np.array(v, dtype=np.float64)
        raise InputError(f"attrs[{key!r}]: a list must be all str, all bool, all int or all numbers")
    raise InputError(f"attrs[{key!r}]: unsupported type {type(v).__name__} (use str, int, float, bool, None, a list "
                     f"of those, or a nested dict)")


def _decode(v):
    import h5py

    if isinstance(v, h5py.Empty):
        return None
    if isinstance(v, bytes):
        return v.decode("utf-8")
    if isinstance(v, np.ndarray):
        return [_decode(x) for x in v.tolist()]
    if isinstance(v, np.generic):
        return v.item()
    return v


def write_result(path, *, tau, kappa, ids, attrs: dict, extra: dict | None = None, overwrite: bool = False) -> Path:
    """Write a results file (layout in the module docstring); returns the path.

    tau : (N,) optical depth (dimensionless); kappa : scalar or (N,) cm^2/g; ids : (N,) integers;
    attrs : provenance dict (see module docstring); extra : name -> array, stored under /extra.
    Refuses to replace an existing file unless ``overwrite`` (FileExistsError). Written to a temporary name and
    renamed, so a failure leaves no partial file.
    """
    import h5py

    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; refusing to overwrite it (pass overwrite=True / --force)")
    t = np.asarray(tau, dtype=np.float64)
    if t.ndim != 1:
        raise InputError(f"tau: expected shape (N,), got {t.shape}")
    n = t.shape[0]
    k = np.asarray(kappa, dtype=np.float64)
    if k.ndim != 0 and k.shape != (n,):
        raise InputError(f"kappa: expected a scalar or shape ({n},) to match tau, got {k.shape}")
    i = np.asarray(ids)
    if i.shape != (n,):
        raise InputError(f"ids: expected shape ({n},) to match tau, got {i.shape}")
    if not np.issubdtype(i.dtype, np.integer):
        raise InputError(f"ids: expected integers, got dtype {i.dtype}")
    if not isinstance(attrs, dict):
        raise InputError(f"attrs: expected a dict, got {type(attrs).__name__}")
    flat = flatten_attrs(attrs)
    encoded = {key: _encode(key, v) for key, v in flat.items()}
    extras = {}
    for name, arr in (extra or {}).items():
        if not isinstance(name, str) or not name or "/" in name or name == ".":
            raise InputError(f"extra: dataset names must be non-empty strings without '/', got {name!r}")
        a = np.asarray(arr)
        if a.dtype.kind in "OU":
            if a.dtype.kind == "U":
                a = a.astype(h5py.string_dtype())
            else:
                raise InputError(f"extra[{name!r}]: object arrays cannot be stored")
        extras[name] = a

    with atomic_write(path) as tmp:
        with h5py.File(tmp, "w") as f:
            d = f.create_dataset("tau", data=t)
            d.attrs["format"] = FORMAT_NAME
            d.attrs["format_version"] = np.int64(FORMAT_VERSION)
            d.attrs["units"] = "dimensionless"
            f.create_dataset("kappa", data=k).attrs["units"] = "cm^2/g"
            f.create_dataset("ids", data=i.astype(np.int64, copy=False))
            if extras:
                g = f.create_group("extra")
                for name, a in extras.items():
                    g.create_dataset(name, data=a)
            for key, v in encoded.items():
                f.attrs[key] = v
    return path


def read_result(path) -> dict:
    """Read a results file: ``{'tau', 'kappa', 'ids'}`` arrays (kappa a float when stored as a scalar),
    ``'extra'`` (name -> array, {} if none) and ``'attrs'`` (flat '.'-keyed dict of Python values)."""
    import h5py

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"sphtau result file not found: {path}")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise InputError(f"{path}: not a readable HDF5 file ({exc})") from None
    with f:
        missing = [name for name in ("tau", "kappa", "ids") if name not in f]
        if missing or f["tau"].attrs.get("format") != FORMAT_NAME:
            raise InputError(f"{path}: not a sphtau result file (missing {missing or 'the format marker'})")
        k = f["kappa"][()]
        out = {
            "tau": f["tau"][()],
            "kappa": float(k) if np.ndim(k) == 0 else k,
            "ids": f["ids"][()],
            "extra": {},
            "attrs": {key: _decode(v) for key, v in f.attrs.items()},
        }
        if "extra" in f:
            for name, d in f["extra"].items():
                a = d[()]
                if d.dtype.kind == "O" or h5py.check_string_dtype(d.dtype) is not None:
                    a = d.asstr()[()]
                out["extra"][name] = a
    return out
