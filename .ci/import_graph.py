"""The import graph of fgfusion/ and kalman_baseline/: modules, imports, circles (.ci/run prints it).

Every import is counted, those inside functions too (grimp parses the whole module), the
``TYPE_CHECKING`` ones included. A circle is a strongly connected set of modules (more than one
module reaching each other); each is printed with one cycle through it, and any fails (exit 1).

    python .ci/import_graph.py [--top N]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import grimp

PACKAGES = ("fgfusion", "kalman_baseline")


def build():
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    return grimp.build_graph(*PACKAGES, include_external_packages=False, cache_dir=None)


def edges(graph) -> dict[str, set[str]]:
    out = {m: set() for m in graph.modules}
    for m in graph.modules:
        out[m] = {t for t in graph.find_modules_directly_imported_by(m) if t in out}
    return out


def circles(adj: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's strongly connected components with more than one module."""
    index, low, stack, on, comps, n = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = n[0]
        n[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(adj[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                comps.append(sorted(comp))

    sys.setrecursionlimit(10000)
    for v in sorted(adj):
        if v not in index:
            visit(v)
    return comps


def a_cycle(adj, comp) -> list[str]:
    """One cycle inside a component (a shortest path back to its first module)."""
    members, start = set(comp), comp[0]
    prev, frontier = {start: None}, [start]
    while frontier:
        nxt = []
        for v in frontier:
            for w in sorted(adj[v] & members):
                if w == start:
                    path = [v]
                    while prev[path[-1]] is not None:
                        path.append(prev[path[-1]])
                    return [start] + path[::-1][1:] + [start]
                if w not in prev:
                    prev[w] = v
                    nxt.append(w)
        frontier = nxt
    return comp


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--top", type=int, default=5, help="list the N biggest modules (lines)")
    a = ap.parse_args(argv)
    graph = build()
    adj = edges(graph)
    # packages' __init__ are modules too; an import of a package counts once per importing module
    n_imports = sum(len(v) for v in adj.values())
    comps = circles(adj)
    print(f"import graph of {', '.join(PACKAGES)}: {len(adj)} modules, {n_imports} imports, {len(comps)} circles")
    for c in comps:
        print("  circle: " + " -> ".join(m for m in a_cycle(adj, c)) + f"   ({len(c)} modules)")
    root = Path(__file__).resolve().parent.parent
    sizes = []
    for m in adj:
        p = root.joinpath(*m.split("."))
        f = p / "__init__.py" if p.is_dir() else p.with_suffix(".py")
        if f.is_file():
            sizes.append((len(f.read_text().splitlines()), m))
    print("biggest modules: " + ", ".join(f"{m} {n}" for n, m in sorted(sizes, reverse=True)[:a.top]))
    return 1 if comps else 0  # a circle fails CI (the layer contract forbids them too)


if __name__ == "__main__":
    raise SystemExit(main())
