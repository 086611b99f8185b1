"""The package's modules import each other without a cycle, function-level imports included; the product's modules
never import the studies; and only the commands parse arguments (docs/architecture.md, "The repository, layer by
layer")."""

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
COMMANDS = ("r2diff.commands", "r2diff.cli")


def within(module: str, packages: tuple[str, ...]) -> bool:
    return any(module == p or module.startswith(p + ".") for p in packages)


def test_the_product_does_not_import_the_studies():
    """docs/architecture.md: the studies use the product, never the other way round; the commands, which call
    both, are the one layer above them."""
    def is_study(module: str) -> bool:
        return within(module, STUDIES)

    graph = import_graph()
    product = [m for m in graph if not is_study(m) and not within(m, COMMANDS)]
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


def test_only_the_commands_parse_arguments():
    """Every option is defined in r2diff.commands; the library below it takes values, never a parser or its
    namespace, and never imports the commands."""
    graph = import_graph()
    assert "r2diff.commands.train" in graph and "r2diff.commands" in graph["r2diff.commands.train"]
    library = [m for m in graph if not within(m, COMMANDS)]
    uses_commands = {m: sorted(d for d in graph[m] if within(d, COMMANDS)) for m in library
                     if any(within(d, COMMANDS) for d in graph[m])}
    assert not uses_commands, f"library modules importing the commands: {uses_commands}"
    parsing = []
    for path in sorted(PACKAGE.rglob("*.py")):
        if within(module_name(path), COMMANDS):
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module] if isinstance(node, ast.ImportFrom) else []
            if "argparse" in names:
                parsing.append(module_name(path))
    assert not parsing, f"library modules that import argparse: {sorted(set(parsing))}"
