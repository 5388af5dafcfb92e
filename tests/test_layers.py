"""The import layers of docs/architecture.md, read from the source (every import, also inside functions).

    gizmo_gym core (errors, config, sharding, pose, actions, metrics, rewards)
      -> gizmo_gym.render -> gizmo_gym.tasks -> gizmo_gym env layer (scoring, conversation, env, env_config)
      -> expert -> trainers -> upstream

``upstream`` (the parse/generate adapter) reuses the evaluation episode loop of ``trainers``; nothing below it
imports it. A module may import its own layer or lower ones; within ``gizmo_gym.render`` and ``gizmo_gym.tasks`` only their
own package and lower layers. No import cycles between modules or between packages, and no private
(``_name``) import across modules.
"""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("gizmo_gym", "expert", "trainers", "upstream")
CORE = {"gizmo_gym", "gizmo_gym.errors", "gizmo_gym.config", "gizmo_gym.sharding", "gizmo_gym.pose",
        "gizmo_gym.actions", "gizmo_gym.metrics", "gizmo_gym.rewards", "gizmo_gym.workers"}


def layer(module: str) -> tuple[int, str]:
    """(rank, unit): imports go to a lower rank, or to the same unit."""
    if module in CORE:
        return 0, "core"
    if module.startswith("gizmo_gym.render"):
        return 1, "render"
    if module.startswith("gizmo_gym.tasks"):
        return 2, "tasks"
    if module.startswith("gizmo_gym."):
        return 3, "env"
    top = module.split(".")[0]
    return {"expert": (4, "expert"), "trainers": (5, "trainers"), "upstream": (6, "upstream")}[top]


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            rel = path.relative_to(ROOT).with_suffix("")
            parts = list(rel.parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join(parts)] = path
    return mods


MODULES = _modules()


def _resolve(name: str) -> str | None:
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _imports() -> list[tuple[str, str, str | None, int]]:
    """(importer, imported module, imported name or None, line) for every project-internal import."""
    out = []
    for mod, path in MODULES.items():
        is_pkg = path.name == "__init__.py"
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Import):
                for a in node.names:
                    if a.name.split(".")[0] in PACKAGES:
                        out.append((mod, _resolve(a.name), None, node.lineno))
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = mod.split(".")
                    base = base[: len(base) - node.level + (1 if is_pkg else 0)]
                    source = ".".join(base + ([node.module] if node.module else []))
                else:
                    source = node.module or ""
                if source.split(".")[0] not in PACKAGES:
                    continue
                for a in node.names:
                    target = _resolve(f"{source}.{a.name}")  # a submodule imported by name, or a name in source
                    out.append((mod, target, None if target != _resolve(source) else a.name, node.lineno))
    return [(a, b, n, line) for a, b, n, line in out if b is not None and b != a]


IMPORTS = _imports()


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one node (Tarjan)."""
    index, low, stack, on, found, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(edges.get(v, ())):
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
                found.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return found


def test_the_reader_sees_every_package():
    assert {"gizmo_gym.env", "gizmo_gym.render.observation", "gizmo_gym.tasks.generate", "expert.policy",
            "trainers.grpo", "upstream.keyframes"} <= set(MODULES)
    assert any(a == "gizmo_gym.env" and b == "gizmo_gym.actions" for a, b, _, _ in IMPORTS)


def test_imports_go_down_the_layers():
    bad = []
    for a, b, _, line in IMPORTS:
        (ra, ua), (rb, ub) = layer(a), layer(b)
        if rb > ra or (rb == ra and ua != ub):
            bad.append(f"{MODULES[a].relative_to(ROOT)}:{line} {a} ({ua}) imports {b} ({ub})")
    assert not bad, "imports against the layer order:\n" + "\n".join(bad)


@pytest.mark.parametrize("level", ["module", "layer unit"])
def test_no_import_cycles(level):
    def key(m):
        return m if level == "module" else layer(m)[1]

    edges = defaultdict(set)
    for a, b, _, _ in IMPORTS:
        if key(a) != key(b):
            edges[key(a)].add(key(b))
    assert _cycles(edges) == []


def test_no_private_name_imported_across_modules():
    bad = [f"{MODULES[a].relative_to(ROOT)}:{line} imports {b}.{n}" for a, b, n, line in IMPORTS
           if n is not None and n.startswith("_") and not n.startswith("__")]
    assert not bad, "\n".join(bad)


def test_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
