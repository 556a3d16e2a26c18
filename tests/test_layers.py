"""The layers of the code (README "Layout"): every import points down, and no project module
imports itself back through others.  Read from the source (every ``import`` statement, also
those inside functions), not from what happens to be loaded."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("hdd_core", "bridge", "rt_plant", "hdd_scenario", "rt_controller", "telemetry", "hdd_hil")
FOUNDATION = "hdd_core"
APPLICATION = "hdd_hil"          # the command line, the launcher, replay and the subcommands
#: the node process mains: they wire a layer's objects to telemetry's
PROCESS_MAINS = {"rt_plant.__main__", "rt_controller.__main__", "telemetry.__main__"}


def layer(mod: str) -> int:
    """0 foundation < 1 bus < 2 plant, scenario and controller < 3 telemetry < 4 process mains < 5 application."""
    if mod in PROCESS_MAINS:
        return 4
    return {"hdd_core": 0, "bridge": 1, "rt_plant": 2, "hdd_scenario": 2, "rt_controller": 2, "telemetry": 3,
            "hdd_hil": 5}[mod.split(".")[0]]


def module_files() -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(f.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            mods[".".join(parts)] = f
    return mods


def imports_of(mod: str, source: str, known: set[str], is_package: bool = False) -> set[str]:
    """The project modules ``mod``'s source imports (``from pkg import name`` counts as
    ``pkg.name`` when that is a module, else as ``pkg``)."""
    out = set()
    base = mod.split(".") if is_package else mod.split(".")[:-1]
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                stem = base[:len(base) - (node.level - 1)]
                target = ".".join(stem + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            names = [f"{target}.{a.name}" if f"{target}.{a.name}" in known else target for a in node.names]
        else:
            continue
        for n in names:
            while n and n not in known:          # a name inside a module: the module
                n = n.rpartition(".")[0]
            if n and n.split(".")[0] in PACKAGES:
                out.add(n)
    out.discard(mod)
    return out


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    files = module_files()
    known = set(files)
    return {m: imports_of(m, f.read_text(), known, f.name == "__init__.py") for m, f in files.items()}


def test_the_reader_sees_lazy_and_relative_imports():
    known = {"hdd_core", "hdd_core.errors", "hdd_hil", "hdd_hil.cli", "telemetry", "telemetry.layout"}
    src = "from . import layout\ndef f():\n    from hdd_hil.cli import main\n    import hdd_core.errors\n"
    assert imports_of("telemetry.review", src, known) == {"telemetry.layout", "hdd_hil.cli", "hdd_core.errors"}


def test_every_package_is_read(graph):
    for pkg in PACKAGES:
        assert sum(m.split(".")[0] == pkg for m in graph) >= 2, pkg
    assert {"hdd_core.errors", "hdd_core.config", "hdd_core.ops", "hdd_core.rt", "hdd_core.floor",
            "hdd_core.limits", "hdd_core.output", "hdd_hil.cli", "hdd_hil.launcher", "hdd_hil.replay"} <= set(graph)


def test_the_foundation_imports_only_itself(graph):
    bad = {m: sorted(t for t in ts if not t.startswith(FOUNDATION)) for m, ts in graph.items()
           if m.startswith(FOUNDATION)}
    assert not {m: t for m, t in bad.items() if t}


@pytest.mark.parametrize("pkg", ["hdd_core", "bridge", "rt_plant", "hdd_scenario", "rt_controller", "telemetry"])
def test_no_layer_below_imports_the_application(graph, pkg):
    up = {m: sorted(t for t in ts if t.split(".")[0] == APPLICATION) for m, ts in graph.items()
          if m.split(".")[0] == pkg}
    assert not {m: t for m, t in up.items() if t}


def test_every_import_points_down(graph):
    up = sorted(f"{m} -> {t}" for m, ts in graph.items() for t in ts if layer(t) > layer(m))
    assert not up


def test_no_import_cycles(graph):
    """Tarjan's strongly connected components: any component of more than one module is a circle."""
    index, low, stack, on, circles = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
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
                circles.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    assert not circles


def test_only_hdd_core_jit_imports_numba():
    """Every numba kernel compiles through ``hdd_core.jit.njit`` (the compile cache's one place,
    issue 23: a read-only checkout of another user), so no other module imports numba."""
    files = module_files()
    users = []
    for m, f in files.items():
        for node in ast.walk(ast.parse(f.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else [])
            if any(n == "numba" or n.startswith("numba.") for n in names):
                users.append(m)
    assert sorted(set(users)) == ["hdd_core.jit"], users


def reach(graph, start: str) -> set[str]:
    """Every module ``start`` imports, directly or through others (also imports inside functions)."""
    seen, todo = set(), [start]
    while todo:
        for t in graph.get(todo.pop(), ()):
            if t not in seen:
                seen.add(t)
                todo.append(t)
    return seen


#: the plant process's own modules: what the controller's package must never load
PLANT_PROCESS = {"rt_plant.emulator", "rt_plant.__main__"}


def test_the_plant_never_reaches_the_controller(graph):
    """No rt_plant module imports rt_controller, directly or through the shared packages (the
    scenario, the verdict's rules and the controller protocol sit in hdd_scenario and hdd_core)."""
    bad = {m: sorted(t for t in reach(graph, m) if t.split(".")[0] == "rt_controller")
           for m in graph if m.split(".")[0] == "rt_plant"}
    assert not {m: t for m, t in bad.items() if t}


def test_the_controller_never_reaches_the_plant_process(graph):
    """rt_controller steps the plant *model* offline (rt_plant.plant, the design layer's
    rt_plant.discrete), never the plant process (its emulator loop and main)."""
    bad = {m: sorted(reach(graph, m) & PLANT_PROCESS) for m in graph if m.split(".")[0] == "rt_controller"}
    assert not {m: t for m, t in bad.items() if t}


def test_the_shared_layer_reaches_neither_process(graph):
    bad = {m: sorted(t for t in reach(graph, m) if t.split(".")[0] == "rt_controller" or t in PLANT_PROCESS)
           for m in graph if m.split(".")[0] in ("hdd_scenario", "hdd_core")}
    assert not {m: t for m, t in bad.items() if t}
    assert {"hdd_scenario.scenario", "hdd_scenario.trajectory", "hdd_scenario.verdict", "hdd_core.law"} <= set(graph)


def test_the_plant_process_loads_no_controller_module():
    """What is loaded, not only what is written: the plant's main and emulator imported in a
    fresh interpreter, and a scenario loaded, leave no rt_controller module in sys.modules."""
    import subprocess
    import sys

    code = ("import sys, rt_plant.__main__, rt_plant.emulator\n"
            "from hdd_scenario.scenario import load_scenario\n"
            "load_scenario('demo').trajectory()\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] == 'rt_controller'))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"


def test_every_project_import_names_a_module_that_exists():
    """``from rt_controller.scenario import ...`` after the scenario moved would read as an import of
    the package rt_controller above (and fail only when that line runs): every absolute import of a
    project module names one that exists."""
    files = module_files()
    known = set(files)
    missing = []
    for m, f in files.items():
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
                targets = [node.module]
            else:
                continue
            missing += [f"{m}: {t}" for t in targets if t.split(".")[0] in PACKAGES and t not in known]
    assert not missing
