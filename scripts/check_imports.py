#!/usr/bin/env python3
"""The house as drawn from its imports: rooms (the folders of mav_ahrs/ and its loose modules), the
arrows between them, and what must not be there.

    .venv/bin/python scripts/check_imports.py            # the rooms by floor, then the checks
    .venv/bin/python scripts/check_imports.py --arrows   # also every arrow, with the modules behind it
    .venv/bin/python scripts/check_imports.py --modules  # also the import graph inside each room
    .venv/bin/python scripts/check_imports.py --scope service/   # fail only on what involves a room

Every ``import`` / ``from ... import`` of a mav_ahrs module counts, at any depth (a lazy import in a
function is a dependency too, only a later one). A room is a folder directly under mav_ahrs/
(``core``, ``io``, ``pipeline``, ``service``, ...) or a loose module (``config``, ``bit``, ...);
the package's own ``__init__`` is the public facade and is left out. Floors are counted from the
bottom: a room's floor is one above the highest room it imports, so every arrow runs down.

Exit status 1 (and a line per finding) if:

* the module graph has a cycle (modules importing each other, directly or round a loop; imports
  under ``if TYPE_CHECKING:`` are never run and do not count here, but do count as room arrows);
* the room graph has a cycle: an arrow running back up (no floors can be drawn then);
* a file in mav_ahrs/ is over 500 lines, or a function in it over 80 lines.

With ``--scope ROOM`` (repeatable) only the cycles that involve that room count against the exit
status; the others are still printed, as "elsewhere".
"""

from __future__ import annotations

import argparse
import ast
import sys
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "mav_ahrs"
MAX_FILE_LINES = 500
MAX_FUNCTION_LINES = 80


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _type_checking_nodes(tree: ast.AST) -> set[int]:
    """ids of the nodes inside ``if TYPE_CHECKING:`` blocks (imported for annotations only)."""
    inside: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and (
            (isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING")
            or (isinstance(node.test, ast.Attribute) and node.test.attr == "TYPE_CHECKING")
        ):
            for stmt in node.body:
                inside |= {id(n) for n in ast.walk(stmt)}
    return inside


def imports_of(path: Path, modules: set[str], runtime_only: bool = False) -> set[str]:
    """The mav_ahrs modules a file imports (a name imported from a package that is a module counts
    as that module: ``from mav_ahrs.io.mavlink import signing``). ``runtime_only``: without the imports
    under ``if TYPE_CHECKING:``, which are never executed and so cannot make an import cycle."""
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    tree = ast.parse(path.read_text(), str(path))
    skip = _type_checking_nodes(tree) if runtime_only else set()
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            targets = [f"{base}.{alias.name}" for alias in node.names] + [base]
        else:
            continue
        for target in targets:
            while target and target not in modules:
                target = target.rpartition(".")[0]
            if target and target != name and target.startswith("mav_ahrs"):
                found.add(target)
    # "from mav_ahrs.io.mavlink import signing" adds both mav_ahrs.io.mavlink.signing and mav_ahrs.io.mavlink:
    # keep the deepest.
    return {m for m in found if not any(o != m and o.startswith(m + ".") for o in found)}


def room_of(module: str) -> str | None:
    parts = module.split(".")
    if len(parts) == 1:
        return None  # mav_ahrs/__init__: the public facade, above the house
    room = parts[1]
    is_package = (PACKAGE / room).is_dir()
    return f"{room}/" if is_package else f"{room}.py"


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one node (Tarjan), each as a sorted list."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    sys.setrecursionlimit(10000)
    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def floors(graph: dict[str, set[str]]) -> dict[str, int]:
    """Floor 0: imports no other room; else one above the highest room it imports (acyclic graph)."""
    floor: dict[str, int] = {}

    def of(v: str) -> int:
        if v not in floor:
            floor[v] = 1 + max((of(w) for w in graph.get(v, ())), default=-1)
        return floor[v]

    for v in graph:
        of(v)
    return floor


def long_functions(path: Path) -> list[tuple[str, int, int]]:
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            n = (node.end_lineno or node.lineno) - node.lineno + 1
            if n > MAX_FUNCTION_LINES:
                out.append((node.name, node.lineno, n))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--arrows", action="store_true", help="list every arrow between rooms")
    ap.add_argument("--modules", action="store_true", help="list the imports inside each room")
    ap.add_argument("--scope", action="append", default=[], metavar="ROOM", help="e.g. service/")
    args = ap.parse_args(argv)
    files = sorted(p for p in PACKAGE.rglob("*.py") if "__pycache__" not in p.parts)
    modules = {module_name(p) for p in files}
    graph = {module_name(p): imports_of(p, modules) for p in files}
    runtime_graph = {module_name(p): imports_of(p, modules, runtime_only=True) for p in files}
    rooms: dict[str, set[str]] = defaultdict(set)
    why: dict[tuple[str, str], set[str]] = defaultdict(set)
    inside: dict[str, set[str]] = defaultdict(set)
    for src, targets in graph.items():
        a = room_of(src)
        if a is None:
            continue
        rooms[a]
        for dst in targets:
            b = room_of(dst)
            if b is None or b == a:
                if b == a:
                    inside[a].add(f"{src} -> {dst}")
                continue
            rooms[a].add(b)
            why[(a, b)].add(f"{src} -> {dst}")
    problems: list[str] = []
    elsewhere: list[str] = []

    def counts(cycle_rooms: set[str | None]) -> bool:
        return not args.scope or bool(cycle_rooms & set(args.scope))

    for cycle in cycles(runtime_graph):  # rooms (below) count type-only imports too
        text = "module cycle: " + " <-> ".join(cycle)
        (problems if counts({room_of(m) for m in cycle}) else elsewhere).append(text)
    room_cycles = cycles(rooms)
    for cycle in room_cycles:
        text = "room cycle (an arrow running back up): " + " <-> ".join(cycle)
        (problems if counts(set(cycle)) else elsewhere).append(text)
    # Floors over the rooms, a cycle's rooms drawn as one block ({a b}) until it is broken.
    block = {r: r for r in rooms}
    for cycle in room_cycles:
        name = "{" + " ".join(cycle) + "}"
        for r in cycle:
            block[r] = name
    condensed: dict[str, set[str]] = defaultdict(set)
    for a, targets in rooms.items():
        condensed[block[a]] |= {block[b] for b in targets if block[b] != block[a]}
    floor = floors(condensed)
    n_arrows = sum(len(v) for v in rooms.values())
    top = max(floor.values())
    down = "every one down" if not room_cycles else f"{len(room_cycles)} cycle(s) drawn as one block"
    print(f"{len(rooms)} rooms on {top + 1} floors, {n_arrows} arrows, {down}")
    for level in range(top, -1, -1):
        names = sorted(r for r, f in floor.items() if f == level)
        print(f"  floor {level}: {'  '.join(names)}")
    if args.arrows:
        for (a, b), mods in sorted(why.items()):
            print(f"{a} -> {b}: " + ", ".join(sorted(mods)))
    if args.modules:
        for room, edges in sorted(inside.items()):
            print(f"[{room}] " + ", ".join(sorted(edges)))
    for path in files:
        lines = len(path.read_text().splitlines())
        rel = path.relative_to(ROOT)
        if lines > MAX_FILE_LINES:
            problems.append(f"{rel}: {lines} lines (at most {MAX_FILE_LINES})")
        for name, line, n in long_functions(path):
            problems.append(f"{rel}:{line}: {name} is {n} lines (at most {MAX_FUNCTION_LINES})")
    for p in elsewhere:
        print(f"elsewhere (outside --scope): {p}")
    for p in problems:
        print(p)
    print("ok" if not problems else f"{len(problems)} problem(s)")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
