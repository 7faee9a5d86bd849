"""The layer rules, read from the code's imports (no module is imported):

- `mocap` imports nothing of the project (it runs on the Motive PC);
- flight and policy code (and what they import) never import torch, PyBullet or `sim` at module level; the one
  `--sim` branch of `fly` imports `sim` inside a function;
- no import cycles between the project's modules (module-level imports);
- docs/ARCHITECTURE.md names every module.
"""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("tello_npe", "mocap", "sim")
HEAVY = ("torch", "pybullet", "gymnasium", "stable_baselines3", "sim")


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            parts = path.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            out[name] = path
    return out


MODULES = _modules()


def _imports(path: Path, top_level_only: bool) -> set[str]:
    """Absolute module names imported by the file (module level only, or everywhere)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    nodes = tree.body if top_level_only else list(ast.walk(tree))
    if top_level_only:  # module level includes try/if blocks at top level, not functions or classes
        stack, nodes = list(tree.body), []
        while stack:
            n = stack.pop()
            nodes.append(n)
            if isinstance(n, (ast.Try, ast.If, ast.With)):
                stack.extend(ast.iter_child_nodes(n))
    names = set()
    for n in nodes:
        if isinstance(n, ast.Import):
            names |= {a.name for a in n.names}
        elif isinstance(n, ast.ImportFrom) and n.module and n.level == 0:
            names.add(n.module)
            names |= {f"{n.module}.{a.name}" for a in n.names if f"{n.module}.{a.name}" in MODULES}
    return names


def _project(names: set[str]) -> set[str]:
    return {n for n in names if n in MODULES}


def _closure(start: str) -> set[str]:
    """Project modules reachable from `start` by module-level imports (parents' __init__ included)."""
    seen, todo = set(), [start]
    while todo:
        m = todo.pop()
        if m in seen or m not in MODULES:
            continue
        seen.add(m)
        parts = m.split(".")
        todo += [".".join(parts[:i]) for i in range(1, len(parts))]
        todo += _project(_imports(MODULES[m], True))
    return seen


def test_mocap_imports_nothing_of_the_project():
    for name, path in MODULES.items():
        if name.split(".")[0] != "mocap":
            continue
        ours = {n for n in _imports(path, False) if n.split(".")[0] in ("tello_npe", "sim")}
        assert not ours, f"{path}: mocap imports {sorted(ours)}"


FLIGHT_ENTRY = ["tello_npe.flight.fly", "tello_npe.flight.replay", "tello_npe.flight.calibrate",
                "tello_npe.policy.runtime", "tello_npe.camera_cli", "tello_npe.cli", "mocap.bridge"]


@pytest.mark.parametrize("entry", FLIGHT_ENTRY)
def test_flight_code_never_loads_torch_pybullet_or_sim(entry):
    for m in _closure(entry):
        heavy = {n for n in _imports(MODULES[m], True) if n.split(".")[0] in HEAVY}
        assert not heavy, f"{MODULES[m]} (reached from {entry}) imports {sorted(heavy)} at module level"


def test_the_one_sim_import_of_fly_is_inside_a_function():
    path = MODULES["tello_npe.flight.fly"]
    everywhere = {n for n in _imports(path, False) if n.split(".")[0] == "sim"}
    assert everywhere <= {"sim.stack"}, everywhere


def test_no_import_cycles():
    graph = {m: _project(_imports(p, True)) - {m} for m, p in MODULES.items()}
    state: dict[str, int] = {}

    def visit(m, path):
        state[m] = 1
        for n in graph.get(m, ()):
            if state.get(n) == 1:
                cycle = path[path.index(n):] + [n] if n in path else [m, n]
                pytest.fail("import cycle: " + " -> ".join(cycle))
            if state.get(n) is None:
                visit(n, path + [n])
        state[m] = 2

    for m in graph:
        if state.get(m) is None:
            visit(m, [m])


def test_the_architecture_page_names_every_module():
    text = (ROOT / "docs" / "ARCHITECTURE.md").read_text(encoding="utf-8")
    missing = []
    for name, path in MODULES.items():
        rel = path.relative_to(ROOT).as_posix()
        if path.name in ("__init__.py", "__main__.py"):
            continue
        if rel not in text and f"`{name}`" not in text:
            missing.append(rel)
    assert not missing, f"docs/ARCHITECTURE.md does not mention: {', '.join(sorted(missing))}"
