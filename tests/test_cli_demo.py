"""``sphtau demo``, the README's first command, in-process via sphtau.cli.main at a reduced size."""
import re

from sphtau.cli import main


def _error_row(out: str, name: str) -> float:
    m = re.search(rf"^\s*{re.escape(name)}\s+([0-9.]+)%", out, flags=re.M)
    assert m, f"no row {name!r} in:\n{out}"
    return float(m.group(1)) / 100.0


def test_demo_runs_end_to_end_and_is_accurate(tmp_path, capsys):
    """The whole job on a small built-in model: table on stdout, figure written, and the interpolated exact tau
    within 1% of the exact line integral (eq. 3.13) at order 3, far closer than the thesis IRS."""
    out_dir = tmp_path / "demo"
    rc = main(["demo", "--particles", "5000", "--order", "3", "--sample", "200", "--output", str(out_dir)])
    out = capsys.readouterr().out
    assert rc == 0
    assert re.search(r"^\s*rays\s+768\s+\(HEALPix order 3, method exact\)", out, flags=re.M)
    err_exact = _error_row(out, "exact line integral")
    err_irs = _error_row(out, "IRS (thesis walk inwards)")
    assert 0.0 < err_exact < 0.01 and err_exact < err_irs / 5
    fig = out_dir / "demo_slices.png"
    assert fig.exists() and fig.stat().st_size > 10_000


def test_demo_refuses_bad_sizes_in_one_line(capsys):
    assert main(["demo", "--particles", "10", "--no-figure"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("sphtau: error: --particles") and err.count("\n") == 1


def test_demo_refuses_to_overwrite_its_figure_without_force(tmp_path, capsys):
    """An existing DIR/demo_slices.png is refused before any work (one line, exit 2); --force overwrites it."""
    import time

    fig = tmp_path / "demo_slices.png"
    fig.write_bytes(b"my figure")
    t0 = time.perf_counter()
    assert main(["demo", "--particles", "1000", "--order", "1", "--sample", "20", "--output", str(tmp_path)]) == 2
    assert time.perf_counter() - t0 < 5.0                   # refused before the model is built
    captured = capsys.readouterr()
    assert captured.err.startswith("sphtau: error: ") and captured.err.count("\n") == 1
    assert str(fig) in captured.err and "--force" in captured.err and captured.out == ""
    assert fig.read_bytes() == b"my figure"
    # --no-figure writes nothing, so it runs
    assert main(["demo", "--particles", "1000", "--order", "1", "--sample", "20", "--output", str(tmp_path),
                 "--no-figure"]) == 0
    assert fig.read_bytes() == b"my figure"
    assert main(["demo", "--particles", "1000", "--order", "1", "--sample", "20", "--output", str(tmp_path),
                 "--force"]) == 0
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
