"""The packages' layering (docs/INTERFACES.md, "Layering"), checked on every import statement:
at the ground floor toolbox (general tooling) and tail_client (the wire schema and the client,
what a robot installs), which import nothing of the project; then policy <- adapters <-
{server, trainer, sim_client}; sim_client reaches the server only through tail_client;
trainer uses sim_client for evaluation; bench sits on top. tail_client imports only the
standard library, numpy and zenoh. Inside server, every module lives in a subpackage, layered
the same way: {store, wire} <- engine <- scheduling <- process. And no two project modules
import each other, directly or through others, even lazily."""
from __future__ import annotations

import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("toolbox", "tail_client", "policy", "adapters", "server", "trainer", "sim_client", "bench")
# what each package may import from the others (a module prefix: "server.engine" would allow
# server.engine and its modules, nothing else of server)
ALLOWED = {
    "toolbox": (),
    "tail_client": (),
    "policy": ("toolbox", "tail_client"),
    "adapters": ("toolbox", "tail_client", "policy"),
    "server": ("toolbox", "tail_client", "policy", "adapters"),
    "sim_client": ("toolbox", "tail_client", "policy", "adapters"),
    "trainer": ("toolbox", "tail_client", "policy", "adapters", "sim_client"),
    "bench": ("toolbox", "tail_client", "policy", "adapters", "server", "trainer", "sim_client"),
}
# server's subpackages: what each may import from the others (the same prefix rule)
SERVER_ALLOWED = {
    "server.store": (),                  # the adapter folder, files, loader, residency, the store
    "server.wire": (),                   # per-client sessions, the metrics replies, the router
    "server.engine": ("server.store", "server.wire"),
    "server.scheduling": ("server.store", "server.wire", "server.engine"),
    "server.process": ("server.store", "server.wire", "server.engine", "server.scheduling"),
}
# everything tail_client may import from outside the project: a robot installs it with these alone
CLIENT_DEPENDENCIES = ("numpy", "zenoh")


def _imports(path: Path):
    """Every module name an import statement in `path` names, lazy ones inside functions and
    TYPE_CHECKING ones included: `from a import b` names a.b (a submodule or a name in a)."""
    here = path.relative_to(ROOT).parent.parts  # the package a relative import starts from
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = [*here[:len(here) - node.level + 1], node.module] if node.level else [node.module]
            yield from (".".join(filter(None, [*base, a.name])) for a in node.names)


def _allowed(package: str, module: str) -> bool:
    top = module.split(".")[0]
    if top not in PACKAGES or top == package:
        return True
    return any(module == a or module.startswith(a + ".") for a in ALLOWED[package])


def _server_allowed(subpackage: str, module: str) -> bool:
    """May a module of `subpackage` (server.store, ...) import `module`? Anything outside
    server is the package rule's; server itself (its __init__) is open to every subpackage."""
    if module.split(".")[0] != "server" or module == "server":
        return True
    own = ".".join(module.split(".")[:2])
    if own == subpackage:
        return True
    return any(module == a or module.startswith(a + ".") for a in SERVER_ALLOWED[subpackage])


def test_no_import_runs_against_the_layering():
    bad = [f"{path.relative_to(ROOT)} imports {module}"
           for package in PACKAGES for path in sorted((ROOT / package).rglob("*.py"))
           for module in _imports(path) if not _allowed(package, module)]
    assert not bad, "\n".join(bad)


def test_the_rule_is_checked_on_something():
    assert sum(1 for p in PACKAGES for _ in (ROOT / p).rglob("*.py")) > 60
    assert not _allowed("policy", "adapters.bottleneck") and not _allowed("sim_client", "server.engine.engine")
    assert not _allowed("tail_client", "policy.config") and not _allowed("tail_client", "bench.testkit")
    assert not _allowed("server", "bench.testkit") and not _allowed("trainer", "bench.fuzz_cases")
    assert _allowed("sim_client", "tail_client.client") and _allowed("trainer", "sim_client.env")
    assert not _allowed("toolbox", "policy.model") and not _allowed("toolbox", "tail_client.protocol")
    assert not _allowed("tail_client", "toolbox.percentile")
    assert all(_allowed(p, "toolbox.files") for p in PACKAGES if p != "tail_client")


def test_server_subpackages_import_only_below_themselves():
    paths = sorted((ROOT / "server").rglob("*.py"))
    loose = [str(p.relative_to(ROOT)) for p in paths if p.parent == ROOT / "server" and p.name != "__init__.py"]
    assert not loose, "server modules outside a subpackage:\n" + "\n".join(loose)
    unknown = sorted({f"server.{p.parent.name}" for p in paths if p.parent != ROOT / "server"} - set(SERVER_ALLOWED))
    assert not unknown, "server subpackages without a layering rule: " + ", ".join(unknown)
    bad = [f"{path.relative_to(ROOT)} imports {module}" for path in paths if path.parent != ROOT / "server"
           for module in _imports(path) if not _server_allowed(f"server.{path.parent.name}", module)]
    assert not bad, "\n".join(bad)


def test_the_server_rule_is_checked_on_something():
    graph = _module_graph()
    assert "server.store.entries" in graph["server.engine.engine"]             # engine reads the store's entries
    assert "server.engine.engine" in graph["server.scheduling.batcher"]
    assert not _server_allowed("server.store", "server.engine.engine")
    assert not _server_allowed("server.engine", "server.scheduling.batcher")
    assert not _server_allowed("server.wire", "server.store.store")
    assert not _server_allowed("server.scheduling", "server.process.app")
    assert _server_allowed("server.process", "server.scheduling.batcher") and _server_allowed("server.store", "server.store.folder")
    assert _server_allowed("server.store", "adapters.file")                   # the package rule's, not this one's


def test_toolbox_imports_nothing_of_the_project():
    paths = sorted((ROOT / "toolbox").rglob("*.py"))
    bad = [f"{path.relative_to(ROOT)} imports {module}" for path in paths for module in _imports(path)
           if module.split(".")[0] in PACKAGES and module.split(".")[0] != "toolbox"]
    assert not bad, "\n".join(bad)
    assert {"command_line", "files", "hardware", "percentile", "progress", "safetensors_io"} <= {p.stem for p in paths}


def test_tail_client_imports_only_the_standard_library_numpy_and_zenoh():
    paths = sorted((ROOT / "tail_client").rglob("*.py"))
    bad = [f"{path.relative_to(ROOT)} imports {module}" for path in paths for module in _imports(path)
           if module.split(".")[0] not in (*sys.stdlib_module_names, *CLIENT_DEPENDENCIES, "tail_client")]
    assert not bad, "\n".join(bad)
    assert {"client", "protocol", "zenoh_config"} <= {p.stem for p in paths}


def _module_graph() -> dict[str, set[str]]:
    """module -> the project modules it imports (a name resolves to its longest prefix that is one)."""
    files = {}
    for path in (p for package in PACKAGES for p in (ROOT / package).rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        files[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path

    def resolve(name: str) -> str:
        while name and name not in files:
            name = name.rpartition(".")[0]
        return name

    return {m: {r for r in map(resolve, _imports(path)) if r and r != m} for m, path in files.items()}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The groups of modules that import each other, directly or through others."""
    def reachable(start):
        seen, todo = set(), [start]
        while todo:
            for n in graph.get(todo.pop(), set()) - seen:
                seen.add(n)
                todo.append(n)
        return seen

    reach = {m: reachable(m) for m in graph}
    groups = {frozenset({m, *(n for n in reach[m] if m in reach[n])}) for m in graph}
    return sorted(sorted(g) for g in groups if len(g) > 1)


def test_no_two_project_modules_import_each_other():
    graph = _module_graph()
    bad = [f"{a} imports {b}" for group in _cycles(graph) for a in group for b in sorted(graph[a] & set(group))]
    assert not bad, "import cycle:\n" + "\n".join(bad)


def test_the_cycle_check_sees_lazy_imports_and_finds_cycles():
    graph = _module_graph()
    assert "sim_client.run_pool" in graph["sim_client.run_summary"]    # under TYPE_CHECKING
    assert "sim_client.render.fast_render" in graph["sim_client.env"]  # inside a method
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []
