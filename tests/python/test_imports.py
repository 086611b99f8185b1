"""The package's modules import each other without a cycle, function-level imports included, and the product's
modules never import the studies (docs/architecture.md, "The repository, layer by layer")."""

import ast
from pathlib import Path

PACKAGE = Path(__file__).parents[2] / "python" / "r2diff"


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(path: Path, modules: set[str]) -> set[str]:
    """Every r2diff module `path` imports anywhere in its body (a from-import of a module's name counts as the
    module; a package's name as its __init__)."""
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1] + ([base] if base else []))
            found |= {f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names}
    return {m for m in found if m in modules and m != name}


def import_graph() -> dict[str, set[str]]:
    paths = sorted(PACKAGE.rglob("*.py"))
    modules = {module_name(p) for p in paths}
    return {module_name(p): imports_of(p, modules) for p in paths}


STUDIES = ("r2diff.evaluation", "r2diff.baselines")


def test_the_product_does_not_import_the_studies():
    """docs/architecture.md: the studies use the product, never the other way round; the command table, which
    loads every subcommand by name, is the one module outside them that names them."""
    def is_study(module: str) -> bool:
        return any(module == s or module.startswith(s + ".") for s in STUDIES)

    graph = import_graph()
    product = [m for m in graph if not is_study(m) and m != "r2diff.commands"]
    assert "r2diff.model.export" in product and "r2diff.data.storage" in product
    leaks = {m: sorted(filter(is_study, graph[m])) for m in product if any(map(is_study, graph[m]))}
    assert not leaks, f"product modules importing the studies: {leaks}"


def test_no_module_imports_itself_through_others():
    graph = import_graph()
    assert "r2diff.evaluation.suite" in graph and "r2diff.model.export" in graph["r2diff.evaluation.methods"]
    cycles = []

    def visit(node: str, trail: list[str], done: set[str]) -> None:
        if node in trail:
            cycles.append(trail[trail.index(node):] + [node])
            return
        if node in done:
            return
        for nxt in sorted(graph[node]):
            visit(nxt, trail + [node], done)
        done.add(node)

    done: set[str] = set()
    for node in sorted(graph):
        visit(node, [], done)
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles[:5])
