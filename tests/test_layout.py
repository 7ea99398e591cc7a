"""The layout is the data flow: no import from a lower stage to a higher one, no import circle, modules of a
readable size. Parses the imports of every module of src/sphtau (also those inside functions)."""
import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
PKG = SRC / "sphtau"

# stage of each module (longest matching dotted prefix wins): a module may import its own stage and below
STAGES = {
    "errors": 0, "units": 0, "validate": 0, "threads": 0, "kernel": 0, "healpix": 0, "linalg": 0, "refcount": 0,
    "particles": 1, "tree": 1, "opacity": 1,
    "geometry": 2, "fields": 2,
    "rays": 3,
    "integrate": 4,
    "interpolate": 5, "read_radii": 5,
    "inward": 6, "inward_delaunay": 6,
    "adaptive": 7,
    "api": 8, "io": 8, "models": 8, "tau_order": 8, "": 8,          # "": the package itself (the public API)
    "sim": 9,
    "wind": 10,
    "study": 11,
    "commands": 12, "cli": 12,
}
MAX_LINES = 600           # a longer module states why in its docstring ("over 600 lines: ...")


def _modules():
    for f in sorted(PKG.rglob("*.py")):
        parts = f.relative_to(SRC).with_suffix("").parts
        is_pkg = parts[-1] == "__init__"
        if is_pkg:
            parts = parts[:-1]
        yield ".".join(parts), f, is_pkg


def _resolve(mod, is_pkg, node):
    """Absolute module names an ImportFrom/Import node refers to (sphtau only)."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names if a.name.split(".")[0] == "sphtau"]
    if node.level:
        base = mod.split(".") if is_pkg else mod.split(".")[:-1]
        base = base[:len(base) - (node.level - 1)]
        name = ".".join(base + ([node.module] if node.module else []))
    else:
        name = node.module or ""
    if name.split(".")[0] != "sphtau":
        return []
    known = {m for m, _, _ in _modules()}
    out = []
    for a in node.names:              # "from . import x" may import the submodule x
        sub = f"{name}.{a.name}"
        out.append(sub if sub in known else name)
    return out


def _graph():
    g = {}
    for mod, f, is_pkg in _modules():
        deps = set()
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                deps.update(_resolve(mod, is_pkg, node))
        g[mod] = deps - {mod}
    return g


def stage(mod: str) -> int:
    rel = mod.split(".", 1)[1] if "." in mod else ""
    best = None
    for prefix, s in STAGES.items():
        if rel == prefix or rel.startswith(prefix + ".") or prefix == "":
            if best is None or len(prefix) > len(best[0]):
                best = (prefix, s)
    return best[1]


def test_every_module_has_a_stage():
    for mod, _, _ in _modules():
        rel = mod.split(".", 1)[1] if "." in mod else ""
        assert rel == "" or any(rel == p or rel.startswith(p + ".") for p in STAGES if p), mod


def test_no_import_from_a_lower_stage_to_a_higher_one():
    bad = [f"{m} (stage {stage(m)}) imports {d} (stage {stage(d)})"
           for m, deps in _graph().items() for d in sorted(deps)
           if stage(d) > stage(m) and not (m == "sphtau")]
    assert not bad, "\n".join(bad)


def test_no_import_circle():
    g = _graph()
    # a package's __init__ re-exports its modules: "pkg -> pkg.mod" and "pkg.mod -> pkg" is not a circle when
    # the module only takes a sibling through the package; drop the edges into aggregating __init__s
    pkgs = {m for m, _, is_pkg in _modules() if is_pkg}
    edges = {m: {d for d in deps if d not in pkgs} for m, deps in g.items()}
    index, low, stack, on, cycles = {}, {}, [], set(), []

    def strong(v, counter=[0]):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in edges.get(v, ()):
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in edges:
        if v not in index:
            strong(v)
    assert not cycles, cycles


@pytest.mark.parametrize("mod,path", [(m, f) for m, f, _ in _modules()], ids=lambda x: str(x))
def test_module_size(mod, path):
    text = path.read_text()
    n = text.count("\n")
    if n > MAX_LINES:
        doc = ast.get_docstring(ast.parse(text)) or ""
        assert "over 600 lines:" in doc.lower(), f"{mod}: {n} lines and no reason in its docstring"


HOT_STAGES = ("rays", "integrate", "interpolate", "adaptive", "inward", "api", "sim", "wind")


def test_no_blas_matmul_on_the_hot_paths():
    """No ``@`` in the modules tau and the SPH steps run through: numpy's matmul calls OpenBLAS, whose spinning
    worker threads take the cores numba needs (tau 1.6-1.9x slower on 2 cores; ``sphtau.linalg``)."""
    bad = []
    for mod, f, _ in _modules():
        rel = mod.split(".", 1)[1] if "." in mod else ""
        if not any(rel == p or rel.startswith(p + ".") for p in HOT_STAGES):
            continue
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.BinOp) and isinstance(node.op, ast.MatMult):
                bad.append(f"{mod}:{node.lineno}")
    assert not bad, f"use sphtau.linalg.rows_times (or a numba loop) instead of @ at {bad}"
