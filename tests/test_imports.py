"""The packages' import graph has no circles: every import statement, at module level
or inside a function, between the modules of gateway, plant_emulator and
hydraulic_hil_dbc (a circle makes the order of imports matter and a module's
dependencies twice as hard to read)."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {"gateway": ROOT / "gateway", "plant_emulator": ROOT / "plant_emulator",
            "hydraulic_hil_dbc": ROOT / "dbc"}


def import_graph() -> dict[str, set[str]]:
    """Module -> the package modules it imports (``from . import x`` names ``x``)."""
    files = {(name if f.stem == "__init__" else f"{name}.{f.stem}"): f
             for name, folder in PACKAGES.items() for f in folder.glob("*.py")}
    graph: dict[str, set[str]] = {m: set() for m in files}
    for module, path in files.items():
        package = module if path.stem == "__init__" else module.rsplit(".", 1)[0]
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    parts = package.split(".")[:len(package.split(".")) - node.level + 1]
                    base = ".".join(parts + ([node.module] if node.module else []))
                names = [base] + [f"{base}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            else:
                continue
            graph[module] |= {n for n in names if n in files and n != module}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_cycle_finder_finds_a_circle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_circles():
    graph = import_graph()
    # (read as written: a relative import, one inside a function, a package's module)
    assert {"gateway.config", "hydraulic_hil_dbc.realtime"} <= graph["gateway.cli"]
    assert "gateway.monitor" in graph["gateway.commands"]  # inside cmd_monitor
    assert cycles(graph) == []


def test_the_gateway_never_imports_the_plant_model_nor_the_emulator_the_controller():
    graph = import_graph()
    for module, imports in graph.items():
        if module.startswith("gateway"):
            assert not {i for i in imports if i.startswith("plant_emulator")}, module
        if module.startswith("plant_emulator"):
            assert not {i for i in imports if i.startswith("gateway")}, module


def test_every_error_is_under_the_projects_root():
    """One tree: every exception class the three packages define derives from
    hydraulic_hil_dbc.HilError (the gateway's from GatewayError, the emulator's from
    PlantEmulatorError), but the emulator's signal-flow ``Interrupted``."""
    import importlib
    import inspect

    from gateway.config import GatewayError
    from hydraulic_hil_dbc import HilError
    from plant_emulator.params import PlantEmulatorError

    found = []
    for module in import_graph():
        if module.endswith(("monitor_app", "__main__")):
            continue  # the optional Textual's; a command line's entry
        mod = importlib.import_module(module)
        for name, cls in inspect.getmembers(mod, inspect.isclass):
            if cls.__module__ != module or not issubclass(cls, BaseException):
                continue
            found.append(name)
            if name == "Interrupted":
                continue
            assert issubclass(cls, HilError), f"{module}.{name}"
            side = {"gateway": GatewayError, "plant_emulator": PlantEmulatorError}.get(
                module.split(".")[0])
            assert side is None or issubclass(cls, side), f"{module}.{name}"
    assert {"GatewayError", "ConfigError", "FrameError", "RealtimeError", "FilterError",
            "PlantEmulatorError", "CommandError", "ProfileError"} <= set(found)
