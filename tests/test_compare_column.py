"""sphtau compare --against-column: our schemes against the dump's own tau column (PHANTOM's)."""
import csv
from pathlib import Path

import numpy as np
import pytest

from sphtau import read_phantom
from sphtau.cli import main
from sphtau.study.compare import sweep_schemes
from sphtau.study.metrics import relative_error

WIND = Path(__file__).resolve().parent / "data" / "windbin_00004"


def test_against_column_uses_the_dumps_tau(tmp_path, capsys):
    out = tmp_path / "cmp"
    assert main(["compare", str(WIND), "--against-column", "tau", "--methods", "outward", "--orders", "2",
                 "--rays", "4", "--weight-powers", "2", "--sample", "300", "--no-figures", "--output", str(out)]) == 0
    text = capsys.readouterr().out
    assert "reference column tau" in text and "no speed-up" in text
    rows = list(csv.DictReader(open(out / "compare.csv")))
    assert rows[0]["scheme"].startswith("reference") or "column tau" in str(rows[0])
    # the same numbers from Python: the column as reference_tau, PHANTOM's 99 in the shadow
    snap = read_phantom(WIND)
    comp = sweep_schemes(snap.particles, snap.source, companion=snap.companion, methods=("outward",), orders=(2,),
                         rays=(4,), weight_powers=(2,), sample=300, shadow_value=99.0,
                         reference_tau=snap.column("tau"), reference_label="column tau", warmup=False)
    r = comp.results[0]
    assert r.rel_error == pytest.approx(relative_error(r.tau, snap.column("tau")[comp.reference.sample]))
    assert np.isnan(r.speedup)


@pytest.mark.parametrize("argv, text", [
    (["--against-column", "nope"], "column 'nope' is not in"),
    (["--against-column", "tau", "--sharp-edge"], "--against-column"),
])
def test_against_column_refusals(argv, text, tmp_path, capsys):
    assert main(["compare", str(WIND), *argv, "--no-figures", "--output", str(tmp_path / "c")]) == 2
    assert text in capsys.readouterr().err


def test_against_column_needs_a_dump(tmp_path, capsys):
    assert main(["compare", "--model", "--against-column", "tau", "--output", str(tmp_path / "c")]) == 2
    assert "needs a DUMP" in capsys.readouterr().err
