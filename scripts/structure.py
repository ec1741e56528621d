"""Structure check run by `make lint`: in planner/ and service/, no module over 500 lines, no function over 80
lines, and no import cycle between their modules.

    python scripts/structure.py [--max-file 500] [--max-function 80]
"""

from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("planner", "service")


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(tree: ast.AST, name: str, is_package: bool) -> set[str]:
    """Modules of our packages that this module imports (at any depth: a function-level import counts too)."""
    out = set()
    package = name if is_package else name.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[: len(parts) - node.level + 1] + ([base] if base else []))
            out.add(base)
            out.update(f"{base}.{alias.name}" for alias in node.names)
    return {m for m in out if m.split(".")[0] in PACKAGES}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)):
            return cycle
    return None


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--max-file", type=int, default=500)
    p.add_argument("--max-function", type=int, default=80)
    args = p.parse_args()
    problems = []
    graph: dict[str, set[str]] = {}
    files = sorted(f for pkg in PACKAGES for f in (ROOT / pkg).rglob("*.py"))
    modules = {module_name(f) for f in files}
    for f in files:
        text = f.read_text()
        rel = f.relative_to(ROOT)
        if (lines := text.count("\n")) > args.max_file:
            problems.append(f"{rel}: {lines} lines (limit {args.max_file})")
        tree = ast.parse(text)
        for node in ast.walk(tree):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                length = node.end_lineno - node.lineno + 1
                if length > args.max_function:
                    problems.append(f"{rel}:{node.lineno}: {node.name} is {length} lines (limit {args.max_function})")
        name = module_name(f)
        # An import of a package's name from its own submodule is not an edge: `from planner import x` inside
        # planner/ would be one, so it is kept; edges go to modules that exist.
        deps = {m for m in imports_of(tree, name, f.name == "__init__.py") if m in modules and m != name}
        graph[name] = deps
    # A package imports its own submodules through __init__; a submodule importing its package's __init__ back
    # closes a real cycle, so both edges stay.
    if cycle := find_cycle(graph):
        problems.append("import cycle: " + " -> ".join(cycle))
    for line in problems:
        print(line)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
