"""The visible compile step: the notice when numba's caches are cold, and ``sphtau warmup``."""
import io

import sphtau.commands.warmup as warmup
from sphtau.cli import main


def test_notice_only_when_cold(monkeypatch):
    monkeypatch.setattr(warmup, "_cached", lambda d: False)
    s = io.StringIO()
    assert warmup.compile_notice(stream=s)
    line = s.getvalue()
    assert line.count("\n") == 1 and "compiling kernels (first run only, ~" in line and "sphtau warmup" in line
    assert warmup.cold(("tau", "sim")) == ["tau", "sim"]
    monkeypatch.setattr(warmup, "_cached", lambda d: True)
    s = io.StringIO()
    assert not warmup.compile_notice(stream=s) and s.getvalue() == ""
    monkeypatch.setattr(warmup, "_cached", lambda d: None)        # cannot tell: say nothing
    assert warmup.cold() == []


def test_cache_detection_reads_numbas_index():
    from sphtau.kernel import kernel_f

    kernel_f(0.5)                                                  # compiled (or loaded) and cached on disk
    assert warmup._cached(kernel_f) is True
    assert all(warmup._dispatchers(m) for m in warmup.TAU_PROBES + warmup.SIM_PROBES)


def test_warmup_command_runs_the_parts(monkeypatch, capsys):
    done = []
    monkeypatch.setattr(warmup, "warm_tau", lambda: done.append("tau"))
    monkeypatch.setattr(warmup, "warm_sim", lambda: done.append("sim"))
    assert main(["warmup"]) == 0 and done == ["tau", "sim"]
    assert main(["warmup", "--only", "tau"]) == 0 and done == ["tau", "sim", "tau"]
    assert "tau kernels" in capsys.readouterr().out
    import pytest

    with pytest.raises(SystemExit) as exc:                         # argparse: a usage error
        main(["warmup", "--only", "nope"])
    assert exc.value.code == 2
