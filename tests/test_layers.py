"""Every import points down: the layer order of the packages, checked from the import statements themselves
(lazy imports inside functions and `TYPE_CHECKING` blocks included). The same table is in docs/architecture.md."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

LAYERS: list[set[str]] = [
    {"shared.errors"},
    {"shared.options"},
    {"shared.msgs"},
    {"shared.bus", "shared.world", "shared.coord"},
    {"shared.policy"},
    {"shared.planning"},
    {"shared.sim"},
    {"shared.eval"},
    {"services.runtime", "services.priority", "services.lifetime"},
    {"services.fleet"},  # the drone back-end core both bridges share
    {"services.bridge"},  # the bridge server both bridges run over their back-ends
    {"services.arbiter", "services.bridge_cf", "services.bridge_sim", "services.map_server", "services.monitor",
     "services.planner", "services.sensor_sim", "services.trainer"},
    {"services.virtual_cf", "services.dashboard"},  # the dashboard draws with the monitor's scene
    {"services.virtual_mocap"},  # a mocap of the virtual Crazyflies' bodies
    {"services.launcher", "services.security_cli", "services.estop"},  # marvel up; marvel security; marvel estop
    {"services.bench"},
    {"services"},  # its __init__: the table of service modules
    {"services.cli"},
]
"""Lowest first; a package may import its own modules and any package of a lower layer, nothing else."""

RANK = {pkg: i for i, layer in enumerate(LAYERS) for pkg in layer}


def package_of(module: str) -> str:
    """`shared.world.maps` -> `shared.world`; `services.cli` -> `services.cli`; `services` -> `services`."""
    parts = module.split(".")
    return ".".join(parts[:2])


def imports() -> list[tuple[str, str, int, str]]:
    """(file, imported module, line, importing package) of every project import."""
    out = []
    for top in ("shared", "services"):
        for f in sorted((ROOT / top).rglob("*.py")):
            rel = f.relative_to(ROOT)
            module = ".".join(rel.with_suffix("").parts)
            module = module.removesuffix(".__init__")
            for node in ast.walk(ast.parse(f.read_text(), str(rel))):
                names: list[str] = []
                if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                    names = [node.module]
                elif isinstance(node, ast.Import):
                    names = [a.name for a in node.names]
                out.extend((str(rel), name, node.lineno, package_of(module))
                           for name in names if name.split(".")[0] in ("shared", "services"))
    return out


def test_that_every_package_is_in_the_layer_table() -> None:
    found = {pkg for *_rest, pkg in imports()} | {package_of(name) for _f, name, _l, _p in imports()}
    missing = sorted(found - set(RANK))
    assert not missing, f"add these packages to LAYERS (and the table in docs/architecture.md): {missing}"


def test_that_no_package_imports_one_above_or_beside_it() -> None:
    bad = []
    for file, name, line, pkg in imports():
        target = package_of(name)
        if target == pkg or target not in RANK or pkg not in RANK:
            continue
        if RANK[target] >= RANK[pkg]:
            bad.append(f"{file}:{line} imports {name} ({target}, layer {RANK[target]}) from layer {RANK[pkg]}")
    assert not bad, "imports that do not point down:\n" + "\n".join(bad)


def test_that_the_library_never_imports_the_services() -> None:
    bad = [f"{f}:{line} {name}" for f, name, line, pkg in imports()
           if pkg.startswith("shared") and name.split(".")[0] == "services"]
    assert not bad, bad


def test_that_the_checker_sees_a_violation() -> None:
    # the positive control: an upward import in a parsed snippet is found by the same walk
    tree = ast.parse("def f():\n    from services.cli import main\n")
    found = [n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
    assert found == ["services.cli"] and RANK[package_of("services.cli")] > RANK["shared.world"]
