"""The package's layout as docs/architecture.md draws it: each floor imports only the
floors below it and the shared base, no floor imports the modules beside the data flow,
no two modules import each other, and no private name is imported from another package."""
from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "tofmap"
#: modules every floor may use
BASE = {"errors", "units", "atomic", "text", "rigid", "trajectory", "runfolder"}
#: the data flow, bottom up
FLOORS = ["read", "sync", "nav", "frames", "mapping", "registration", "graph"]
#: what composes the floors into commands: may import anything
TOP = {"sync_offset", "export", "config", "run_files", "nav_run", "pipeline", "demo", "cli", "__init__"}
#: beside the data flow (results, looking at them, the simulator, 2D scans): import floors, never imported by one
BESIDE = {"evaluation", "inspect", "sim", "scan2d"}


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def unit(module: str) -> str:
    """The floor-level unit of a module: its subpackage, or its own name at the top."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def imports(path: Path, top_level_only: bool = False) -> list[tuple[str, list[str]]]:
    """(module imported, names imported from it) for each import of tofmap in ``path``."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    nodes = tree.body if top_level_only else ast.walk(tree)
    found = []
    for node in nodes:
        if isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").startswith("tofmap"):
            found.append((node.module, [a.name for a in node.names]))
        elif isinstance(node, ast.Import):
            found += [(a.name, []) for a in node.names if a.name.startswith("tofmap")]
    return found


def sources() -> list[Path]:
    return sorted(PACKAGE.rglob("*.py"))


def test_every_unit_has_a_place():
    units = {unit(module_name(p)) for p in sources()}
    assert units <= BASE | set(FLOORS) | TOP | BESIDE, units - (BASE | set(FLOORS) | TOP | BESIDE)


def test_no_import_runs_up_a_floor_or_out_to_a_module_beside():
    wrong = []
    for path in sources():
        here = unit(module_name(path))
        for target, _ in imports(path):
            there = unit(target)
            if there == here or here in TOP:
                continue
            if here in BASE:
                ok = there in BASE
            elif here in FLOORS:
                ok = there in BASE or (there in FLOORS and FLOORS.index(there) < FLOORS.index(here))
            else:  # beside
                ok = True
            if not ok:
                wrong.append(f"{module_name(path)} imports {target}")
    assert not wrong, "\n".join(wrong)


def test_no_two_modules_import_each_other_at_load():
    graph = {module_name(p): {t for t, _ in imports(p, top_level_only=True)} for p in sources()}
    circles = sorted({tuple(sorted((a, b))) for a, targets in graph.items() for b in targets
                      if a != b and a in graph.get(b, ())})
    assert not circles, circles


def test_no_private_name_is_imported_from_another_package():
    wrong = []
    for path in sources():
        here = module_name(path)
        for target, names in imports(path):
            private = [n for n in names if n.startswith("_") and not n.startswith("__")]
            if private and unit(target) != unit(here):
                wrong.append(f"{here} imports {private} from {target}")
    assert not wrong, "\n".join(wrong)


def test_the_rules_catch_an_import_up_a_floor(tmp_path):
    """The floor test reads imports inside functions too (where most up-imports hide)."""
    src = tmp_path / "m.py"
    src.write_text("def f():\n    from tofmap.graph.run import optimise_run\n    import tofmap.export\n")
    assert [t for t, _ in imports(src)] == ["tofmap.graph.run", "tofmap.export"]
    assert imports(src, top_level_only=True) == []
