"""The packages' layering (docs/INTERFACES.md, "Layering"), checked on every import statement:
policy <- adapters <- {server, trainer, sim_client}; sim_client reaches the server only
through its client side; trainer uses sim_client for evaluation; bench sits on top."""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("policy", "adapters", "server", "trainer", "sim_client", "bench")
# what each package may import from the others (a module prefix: "server.client" allows
# server.client and nothing else of server)
ALLOWED = {
    "policy": (),
    "adapters": ("policy",),
    "server": ("policy", "adapters"),
    "sim_client": ("policy", "adapters", "server.protocol", "server.client", "server.zenoh_config"),
    "trainer": ("policy", "adapters", "sim_client"),
    "bench": ("policy", "adapters", "server", "trainer", "sim_client"),
}


def _imports(path: Path):
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.module


def _allowed(package: str, module: str) -> bool:
    top = module.split(".")[0]
    if top not in PACKAGES or top == package:
        return True
    return any(module == a or module.startswith(a + ".") for a in ALLOWED[package])


def test_no_import_runs_against_the_layering():
    bad = [f"{path.relative_to(ROOT)} imports {module}"
           for package in PACKAGES for path in sorted((ROOT / package).rglob("*.py"))
           for module in _imports(path) if not _allowed(package, module)]
    assert not bad, "\n".join(bad)


def test_the_rule_is_checked_on_something():
    assert sum(1 for p in PACKAGES for _ in (ROOT / p).rglob("*.py")) > 60
    assert not _allowed("policy", "adapters.bottleneck") and not _allowed("sim_client", "server.engine")
    assert _allowed("sim_client", "server.client") and _allowed("trainer", "sim_client.env")
