"""The rooms: which package may import which, and no module imports another in a circle.

Dependency direction (README, "Layout"): ``dstr`` -> everything; ``study`` and
``recording`` -> ``controller``, ``plant_sim``, ``bus`` (and ``recording`` -> ``study``
for the one metrics module); ``controller`` and ``plant_sim`` -> ``bus``
(``plant_sim`` -> ``controller`` only for the one ZOH helper and loop hygiene).
Imports under ``if TYPE_CHECKING:`` are annotations, not dependencies.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("controller", "plant_sim", "bus", "study", "recording", "dstr")
ALLOWED = {
    "bus": set(),
    "controller": {"bus"},
    "plant_sim": {"bus", "controller"},
    "study": {"controller", "plant_sim", "bus"},
    "recording": {"controller", "plant_sim", "bus", "study"},
    "dstr": set(PACKAGES),
}


def _imports(path: Path) -> set[str]:
    """Modules of the project that ``path`` imports at run time (lazy imports included)."""
    tree = ast.parse(path.read_text(), str(path))
    skip = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            skip.update(id(n) for n in ast.walk(node))
    out = set()
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
            out.update(f"{node.module}.{a.name}" for a in node.names)
    return {m for m in out if m.split(".")[0] in PACKAGES}


def _modules() -> dict[str, set[str]]:
    mods = {}
    for pkg in PACKAGES:
        for f in sorted((ROOT / pkg).glob("*.py")):
            name = pkg if f.stem == "__init__" else f"{pkg}.{f.stem}"
            mods[name] = _imports(f)
    # keep only names that are modules (``from bus import layout`` names bus.layout)
    return {m: {i for i in deps if i in mods and i != m} for m, deps in mods.items()}


def test_every_package_imports_only_what_its_room_allows():
    bad = []
    for mod, deps in _modules().items():
        pkg = mod.split(".")[0]
        for d in deps:
            dp = d.split(".")[0]
            if dp != pkg and dp not in ALLOWED[pkg]:
                bad.append(f"{mod} imports {d}")
    assert not bad, "\n".join(bad)


def test_no_module_imports_another_in_a_circle():
    mods = _modules()
    # a package's __init__ re-exports its modules; an arrow into a package means its __init__
    graph = {m: {d for d in deps if not (m.split(".")[0] == d and "." not in d)} for m, deps in mods.items()}
    state: dict[str, int] = {}
    stack: list[str] = []
    cycles = []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for d in sorted(graph[m]):
            if state.get(d) == 1:
                cycles.append(stack[stack.index(d):] + [d])
            elif d not in state:
                visit(d)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)
    assert not cycles, "import circles:\n" + "\n".join(" -> ".join(c) for c in cycles)


def test_the_cli_is_imported_by_nothing_but_the_entry_point():
    users = [m for m, deps in _modules().items() if "dstr.cli" in deps and m != "dstr.__main__"]
    assert not users, users
