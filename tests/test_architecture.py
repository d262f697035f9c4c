"""The package structure: stages import one way, the bridge never imports the mock or the
tooling, and the bridge and the mock share the vehicle's conventions from one module.

The import graph is read from the sources (every ``import``, module level or inside a
function), so a lazy import cannot hide a cycle.
"""

from __future__ import annotations

import ast
from pathlib import Path

from tests.conftest import ROOT

PACKAGES = ("apc_codegen", "firmware_bridge")

#: Stages in pipeline order: a module may import its own stage or an earlier one, never a later.
#: The vehicle's conventions (PX4's modes, the missions' holds, endpoints, signing, frames) lie
#: below every stage that speaks of the vehicle: the scenarios, the bridge and the mock.
STAGES = ("apc_codegen.errors", "apc_codegen.tables", "firmware_bridge.conventions",
          "apc_codegen.validate", "apc_codegen.design", "apc_codegen.qp", "apc_codegen.pipeline",
          "apc_codegen.emit", "apc_codegen.sim", "apc_codegen.plots", "apc_codegen.bench",
          "apc_codegen.scale", "firmware_bridge", "firmware_bridge.mock", "firmware_bridge.tools",
          "apc_codegen.cli")


def _modules() -> dict[str, Path]:
    mods = {}
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            parts = path.relative_to(ROOT).with_suffix("").parts
            mods[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return mods


def _imports(name: str, path: Path, mods: dict) -> set[str]:
    """The project modules ``name`` imports (a submodule where ``from pkg import sub``)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module is not None:
            base = node.module
            if node.level:
                here = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
                base = ".".join(here[:len(here) - node.level + 1] + [node.module])
            found |= {f"{base}.{a.name}" if f"{base}.{a.name}" in mods else base
                      for a in node.names}
    return {m for m in found if m in mods and m != name}


def _graph() -> dict[str, set[str]]:
    mods = _modules()
    return {name: _imports(name, path, mods) for name, path in mods.items()}


def _stage(module: str) -> int:
    """Index in :data:`STAGES` of the longest stage name that is a prefix of ``module``."""
    matches = [i for i, s in enumerate(STAGES) if module == s or module.startswith(s + ".")]
    assert matches, f"{module} belongs to no stage of STAGES"
    return max(matches, key=lambda i: len(STAGES[i]))


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle, or None (depth-first search, colouring on the way)."""
    state: dict[str, int] = {}
    path: list[str] = []

    def visit(v: str) -> list[str] | None:
        state[v] = 1
        path.append(v)
        for w in sorted(graph[v]):
            if state.get(w) == 1:
                return path[path.index(w):] + [w]
            if w not in state and (found := visit(w)):
                return found
        state[v] = 2
        path.pop()
        return None

    for v in sorted(graph):
        if v not in state and (found := visit(v)):
            return found
    return None


def test_the_import_graph_has_no_cycle():
    cycle = _cycle(_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_stages_import_only_earlier_stages():
    late = [f"{m} ({STAGES[_stage(m)]}) imports {t} ({STAGES[_stage(t)]})"
            for m, targets in _graph().items() for t in sorted(targets)
            if _stage(t) > _stage(m)]
    assert not late, "\n".join(late)


def test_no_bridge_module_imports_the_mock():
    """Only the command line (``apc mock``) and the mock itself reach firmware_bridge.mock."""
    bad = [f"{m} imports {t}" for m, targets in _graph().items()
           if m.startswith("firmware_bridge") and not m.startswith("firmware_bridge.mock")
           for t in targets
           if t.startswith("firmware_bridge.mock")]
    assert not bad, "\n".join(bad)


def test_no_runtime_module_imports_the_tooling():
    """PX4 SITL's launcher, the rig and the PX4 baseline (firmware_bridge.tools) import the
    bridge; nothing of the bridge or the mock imports them."""
    bad = [f"{m} imports {t}" for m, targets in _graph().items()
           if m.startswith("firmware_bridge") and not m.startswith("firmware_bridge.tools")
           for t in targets if t.startswith("firmware_bridge.tools")]
    assert not bad, "\n".join(bad)


#: What the vehicle's conventions define; no other module may define them again.
CONVENTIONS = {"Mode", "OFFBOARD_MAIN_MODE", "AUTO_MAIN_MODE", "FORCE_DISARM_MAGIC",
               "SIGNING_EPOCH", "MISSION_HOLDS", "WIND_TEST_HOLDS", "EARTH_RADIUS", "SIH_HOME",
               "px4_main_mode", "px4_sub_mode", "parse_host_port", "enable_signing",
               "euler_from_quaternion", "quaternion_from_euler", "local_from_geodetic",
               "geodetic_from_local", "parse_signing_key"}


def _defined(path: Path) -> set[str]:
    """Names a module defines at its top level (classes, functions, assignments)."""
    names = set()
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, (ast.ClassDef, ast.FunctionDef)):
            names.add(node.name)
        elif isinstance(node, ast.Assign):
            names |= {t.id for t in node.targets if isinstance(t, ast.Name)}
    return names


def test_the_mock_and_the_bridge_share_the_conventions_module():
    """mock -> conventions <- bridge: firmware_bridge.conventions imports no project module,
    the bridge and the mock both import it, and no other module defines its names again."""
    graph, mods = _graph(), _modules()
    assert graph["firmware_bridge.conventions"] == set()

    def closure(start: str) -> set[str]:
        seen, todo = set(), [start]
        while todo:
            for t in graph[todo.pop()] - seen:
                seen.add(t)
                todo.append(t)
        return seen
    assert "firmware_bridge.conventions" in closure("firmware_bridge.bridge")
    assert "firmware_bridge.conventions" in closure("firmware_bridge.mock.vehicle")
    again = {name: sorted(CONVENTIONS & _defined(path)) for name, path in mods.items()
             if name != "firmware_bridge.conventions" and CONVENTIONS & _defined(path)}
    assert not again, again


def test_generated_files_have_one_writer():
    """One jinja Environment (apc_codegen.emit.writer) renders every template, for the host
    and every target: no other module makes an Environment or a Template, or imports jinja2."""
    where = set()
    for path in _modules().values():
        for node in ast.walk(ast.parse(path.read_text())):
            imports = (isinstance(node, ast.Import) and any(a.name.split(".")[0] == "jinja2"
                                                            for a in node.names)) or \
                      (isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0]
                       == "jinja2")
            makes = isinstance(node, ast.Attribute) and node.attr in ("Environment", "Template")
            if imports or makes:
                where.add(path.relative_to(ROOT).as_posix())
    assert where == {"apc_codegen/emit/writer.py"}, sorted(where)


def test_codegen_settings_have_one_home():
    """accept_tol and the back-off get their defaults in CodegenOptions alone: no other module
    of apc_codegen.emit names them as a literal default."""
    from apc_codegen.emit import options
    for name, path in _modules().items():
        if not name.startswith("apc_codegen.emit") or name == options.__name__:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Subscript) and isinstance(node.slice, ast.Constant) and \
                    node.slice.value in ("accept_tol", "backoff") and \
                    isinstance(getattr(node, "ctx", None), ast.Store):
                raise AssertionError(f"{name} sets {node.slice.value}")


def test_matplotlib_is_configured_in_one_place():
    """``matplotlib.use`` and the pyplot import live in apc_codegen.plots, nowhere else."""
    where = set()
    for path in _modules().values():
        for node in ast.walk(ast.parse(path.read_text())):
            uses = (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                    and node.func.attr == "use"
                    and getattr(node.func.value, "id", "") == "matplotlib")
            pyplot = (isinstance(node, ast.Import) and any(a.name == "matplotlib.pyplot"
                                                           for a in node.names)) or \
                     (isinstance(node, ast.ImportFrom) and node.module == "matplotlib"
                      and any(a.name == "pyplot" for a in node.names))
            if uses or pyplot:
                where.add(path.relative_to(ROOT).as_posix())
    assert where == {"apc_codegen/plots/__init__.py"}, sorted(where)


def test_one_exit_code_table_for_every_error_class_and_the_readme():
    """Each error class has one code of EXIT_CODES, subclasses a builtin, and README's table
    lists exactly EXIT_CODES; the bridge's results exit with codes of the same table."""
    import importlib
    import re

    import apc_codegen.errors as errors
    from apc_codegen.errors import BRIDGE_RESULTS as BRIDGE_CODES
    for name in _modules():
        importlib.import_module(name)
    classes, todo = [], [errors.ApcError]
    while todo:
        subs = todo.pop().__subclasses__()
        classes += [c for c in subs if c.__module__.split(".")[0] in PACKAGES]
        todo += subs
    assert len(classes) >= 9
    for cls in classes:
        assert cls.exit_code in errors.EXIT_CODES, cls
        builtin = [b for b in cls.__mro__[1:] if b.__module__ == "builtins" and b is not object]
        assert builtin and builtin[0] is not Exception, f"{cls.__name__} subclasses no builtin"
    assert set(BRIDGE_CODES.values()) <= set(errors.EXIT_CODES)
    for result, code in BRIDGE_CODES.items():       # each result named in its code's row
        if code:
            assert f"({result}" in errors.EXIT_CODES[code], (result, code)
    from apc_codegen.cli import build_parser
    helptext = "".join(build_parser().format_help().split())     # (argparse wraps at "-")
    for code, text in errors.EXIT_CODES.items():     # `apc --help` prints the same table
        assert "".join(f"{code} {text}".split()) in helptext, code
    readme = (ROOT / "README.md").read_text()
    table = readme.split("## Exit codes", 1)[1].split("\n## ", 1)[0]
    assert {int(c) for c in re.findall(r"^\| (\d+) \|", table, re.M)} == set(errors.EXIT_CODES)
