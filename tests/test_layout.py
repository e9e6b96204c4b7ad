"""The tree says what each module is (issue 12): the pure core imports no Zenoh, Rerun, wall clock,
subprocess or socket, and nothing imports a layer above its own:

    core (0)  <  runtime (1)  <  processes: operator/, channel/, slave/ (2), views (2)  <  commands (3)  <  cli (4)

Every import statement counts, also the ones inside functions (lazy imports are still imports)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RANK = {"core": 0, "runtime": 1, "views": 2, "operator": 2, "channel": 2, "slave": 2, "commands": 3, "cli": 4}
CORE_FORBIDDEN = {"zenoh", "rerun", "subprocess", "socket", "time", "datetime", "threading.Timer", "multiprocessing",
                  "pyarrow", "matplotlib"}


def _layer(dotted: str) -> str | None:
    """teleop.shared.core.x -> core; teleop.operator.station -> operator; teleop.shared.cli -> cli."""
    p = dotted.split(".")
    if p[0] != "teleop" or len(p) < 2:
        return None
    if p[1] == "shared":
        return p[2] if len(p) > 2 and p[2] in RANK else None
    return p[1] if p[1] in RANK else None


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(["teleop", *parts])


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, absolute dotted name) of every import in the file, relative ones resolved."""
    mod = _module_name(path)
    pkg = mod.split(".") if path.name == "__init__.py" else mod.split(".")[:-1]
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = pkg[: len(pkg) - node.level + 1] if node.level else []
            name = ".".join(base + ([node.module] if node.module else []))
            if node.module is None:  # `from . import x`: x is a module
                out += [(node.lineno, f"{name}.{a.name}") for a in node.names]
            else:
                out.append((node.lineno, name))
    return out


def _files() -> list[Path]:
    files = [p for top in ("shared", "operator", "channel", "slave") for p in (ROOT / top).rglob("*.py")]
    assert len(files) > 40
    return sorted(files)


def _own_layer(path: Path) -> str:
    rel = path.relative_to(ROOT).parts
    if rel[0] != "shared":
        return rel[0]
    if rel[1] in ("cli.py", "__init__.py"):
        return "cli"
    assert rel[1] in RANK, f"{path}: every module of shared/ lives in core/, runtime/, views/ or commands/"
    return rel[1]


def test_every_module_of_shared_is_in_a_layer() -> None:
    loose = [p.name for p in (ROOT / "shared").glob("*.py") if p.name not in ("__init__.py", "cli.py")]
    assert loose == [], "shared/ holds only cli.py and the four layers"
    for layer in ("core", "runtime", "views", "commands"):
        assert (ROOT / "shared" / layer / "__init__.py").exists()


@pytest.mark.parametrize("path", _files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_no_module_imports_a_layer_above_its_own(path: Path) -> None:
    own = _own_layer(path)
    bad = []
    for line, name in _imports(path):
        layer = _layer(name)
        if layer is not None and RANK[layer] > RANK[own]:
            bad.append(f"line {line}: {name} ({layer}) from {own}")
        if own == "core" and any(name == f or name.startswith(f + ".") for f in CORE_FORBIDDEN):
            bad.append(f"line {line}: the pure core imports {name}")
    assert bad == [], "\n".join(bad)


def test_the_rule_catches_what_it_should() -> None:
    """The checker itself: a core module that imported zenoh or the node would be reported."""
    assert _layer("teleop.shared.runtime.node") == "runtime" and _layer("teleop.shared.cli") == "cli"
    assert _layer("teleop.slave.robot") == "slave" and _layer("numpy") is None
    imps = {n: ln for ln, n in _imports(ROOT / "shared" / "commands" / "bench_hostile.py")}
    assert "teleop.channel.emulator" in imps and "teleop.shared.runtime.node" in imps  # relative, resolved
    core_mods = {n for p in (ROOT / "shared" / "core").glob("*.py") for _, n in _imports(p)}
    assert "teleop.shared.core.models" in core_mods and "numpy" in core_mods
