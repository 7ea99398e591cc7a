"""Combining studies run in separate folders or sessions from their summaries (``study.json``): the convergence pair
(other resolutions), the seed twins (another ``--seed``) and the models other folders of the same study ran
(``--models``), for ``sphtau sim study binary --tables-only`` (:func:`sphtau.study.binary.run.rewrite_tables`).
Only the stored measurements and orbital-plane images are read, never the runs. ``plan``: the combining study's
:class:`sphtau.study.binary.run.Plan` (its ``r_out``, ``orbits`` and ``base.resolution`` are compared)."""
from __future__ import annotations

import json
import math
from pathlib import Path

from ...errors import InputError
from . import measure as sm


def stored_difference(rows_a, rows_b, r_out: float) -> float:
    """Morphology difference [dex] of two orbital-plane images as ``study.json`` stores them."""
    return sm.log_image_difference(sm.plane_from_stored(rows_a), sm.plane_from_stored(rows_b), r_out)


def load_study(d, what: str) -> dict:
    """The ``study.json`` of another output folder of this study (``what`` names the option, for errors)."""
    path = Path(d) / "study.json"
    if not path.exists():
        raise InputError(f"{what}: {path} does not exist (run the study there first)")
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"{what}: {path} is not a study summary ({exc})") from None


def _check_other(other: dict, path, plan, what: str, keys=("r_out_au", "orbits")) -> dict:
    op = other.get("plan", {})
    mine = {"r_out_au": plan.r_out, "orbits": plan.orbits, "resolution": plan.base.resolution}
    for key in keys:
        if not math.isclose(float(op.get(key, math.nan)), float(mine[key]), rel_tol=1e-9):
            raise InputError(f"{what}: {path} ran {key} = {op.get(key)}, this study {mine[key]}: compare equal "
                             "domains, durations and resolutions")
    rep = other.get("sets", {}).get("reproduction")
    if rep is None:
        raise InputError(f"{what}: {path} holds no reproduction set")
    return rep


def load_convergence(dirs, plan) -> list[dict]:
    """The reproduction-set results of studies at other resolutions (their ``study.json`` in ``dirs``), for the
    convergence column: each must have run the same domain and duration. Returns [{resolution, dir, set}]."""
    out = []
    for d in dirs:
        other = load_study(d, "convergence")
        rep = _check_other(other, d, plan, "convergence")
        out.append({"resolution": int(other["plan"]["resolution"]), "dir": str(d), "set": rep})
    return out


def load_twins(d, plan, seed: int) -> dict:
    """The seed twins from another study folder ``d``: the same level, resolution, domain and duration run with
    another shell-rotation seed (``--seed``). Returns {dir, seed, models: {key: measurements}, planes: {key: image
    rows}} of its reproduction set."""
    other = load_study(d, "twins")
    rep = _check_other(other, d, plan, "twins", keys=("r_out_au", "orbits", "resolution"))
    o_seed = int(other["plan"].get("seed", 0))
    if o_seed == seed:
        raise InputError(f"twins: {d} ran the same seed ({seed}) as this study; a twin study needs another --seed")
    planes = other.get("planes", {})
    models = {k: m for k, m in rep["models"].items() if m is not None}
    missing = [m["case"] for m in models.values() if m["case"] not in planes]
    if missing:
        raise InputError(f"twins: {d}/study.json keeps no orbital-plane image of {', '.join(missing)} (made before "
                         "the images were stored): re-measure it by running the study there again")
    return {"dir": str(d), "seed": o_seed, "models": models,
            "planes": {k: planes[m["case"]] for k, m in models.items()}}


def attach_twins(summary: dict, twins: dict, r_out: float) -> None:
    """Put the seed twins of another study (:func:`load_twins`) into the reproduction set of ``summary``: their
    measurements and the morphology difference of each model from its twin (from the stored images)."""
    rep = summary["sets"]["reproduction"]
    planes = summary.get("planes", {})
    rep["twins"] = {}
    rep["noise_dex"] = {}
    for k, m in rep["models"].items():
        if m is None or k not in twins["models"]:
            continue
        rep["twins"][k] = twins["models"][k]
        if m["case"] in planes:
            rep["noise_dex"][k] = stored_difference(planes[m["case"]], twins["planes"][k], r_out)
    rep["twins_from"] = {"dir": twins["dir"], "seed": twins["seed"]}


def gather(summary: dict, dirs, plan) -> None:
    """Merge into ``summary`` the models that other folders of the same study (level, resolution, domain,
    duration and seed: e.g. one model per process or per session, ``models``) measured and ``summary`` lacks:
    their measurements, run records and orbital-plane images; the morphology differences between the models are
    recomputed from the images."""
    mine = summary["plan"]
    for d in dirs:
        other = load_study(d, "gather")
        _check_other(other, d, plan, "gather", keys=("r_out_au", "orbits", "resolution"))
        op = other["plan"]
        if other.get("level") != summary.get("level") or int(op.get("seed", 0)) != int(mine.get("seed", 0)):
            raise InputError(f"gather: {d} ran level {other.get('level')} with seed {op.get('seed', 0)}, this "
                             f"folder level {summary.get('level')} with seed {mine.get('seed', 0)}: gather runs of "
                             "one study only (seed twins: --twins)")
        for set_name, st in other.get("sets", {}).items():
            dest = summary["sets"].setdefault(set_name, {**st, "models": {}, "twins": {}, "noise_dex": {},
                                                         "morph_diff_dex": {}})
            for part in ("models", "twins"):
                for k, m in st.get(part, {}).items():
                    if m is not None and dest[part].get(k) is None:
                        dest[part][k] = m
                        summary.setdefault("runs", {})[m["case"]] = other.get("runs", {}).get(m["case"])
                        if m["case"] in other.get("planes", {}):
                            summary.setdefault("planes", {})[m["case"]] = other["planes"][m["case"]]
    planes = summary.get("planes", {})

    def diff(a, b):
        if a is None or b is None or a["case"] not in planes or b["case"] not in planes:
            return math.nan
        return stored_difference(planes[a["case"]], planes[b["case"]], plan.r_out)

    for st in summary["sets"].values():
        ms = st["models"]
        st["morph_diff_dex"] = {f"{a}_vs_{b}": diff(ms.get(a), ms.get(b))
                                for a, b in (("reference", "attenuated"), ("attenuated", "cooling"))}
        st["noise_dex"] = {k: diff(ms.get(k), t) for k, t in st.get("twins", {}).items() if t is not None}
    summary["gathered_from"] = [str(d) for d in dirs]
