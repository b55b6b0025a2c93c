"""The package's import structure (issue #26 "house"), read from the source with ``ast``.

Every import counts: module level, inside functions, and ``importlib.import_module("<literal>")``.
Checked: no import cycles; a function-level import of castex's own modules only where it is marked
``# lazy: <reason>`` (a module kept off the fast refusal path / ``--help``), and no more of them than
now; lower layers never import higher ones (:data:`LAYERS`).
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# Function-level imports of own modules, counted as below (one per target module of a statement:
# ``from .a import b, c`` is a, plus a.b / a.c where those are modules or resolve to a again).
# Measured when the CLI's command bodies moved into castex.commands: 43 here (144 before), where the
# workplace's import-graph tool (outside this repository) says 39 — this count adds the API's five import_module("castex_flows…") calls,
# which that tool cannot resolve, and counts `from . import x` once. Lower it when you remove some, never raise it.
MAX_FUNCTION_LEVEL = 43

# Layer of each package / module (the longest matching prefix wins). An import from a lower layer
# into a higher one fails. data/io/config → mesh/render/guidance/textures → stages → flows → api/cli.
LAYERS = {
    # 0: data, io, config and the small records everything else reads
    "castex.errors": 0, "castex.data": 0, "castex.io": 0, "castex.config": 0, "castex.log": 0,
    "castex.lock": 0, "castex.names": 0, "castex.manifest": 0, "castex.cache": 0, "castex.images": 0,
    "castex.interrupt": 0, "castex.device": 0,
    "castex.plugins": 0,  # the registry; builtin.py names implementations as strings, imported lazily
    # 1: geometry, rendering, guidance, textures and what is built on them
    "castex.mesh": 1, "castex.render": 1, "castex.guidance": 1, "castex.textures": 1, "castex.materials": 1,
    "castex.texture_adam": 1, "castex.camera": 1, "castex.optimize": 1, "castex.recovery": 1,
    "castex.export": 1, "castex.qa": 1, "castex.eval": 1, "castex.integrations": 1, "castex.review": 1,
    # 2: the DAG's stages, and what runs them or reads their declarations outside a flow
    "castex.stages": 2,
    "castex.validate": 2,  # checks a whole job, the stages' inputs included
    "castex.export.reexport": 2, "castex.export.report": 2,  # `castex export` reruns the export stage; the report lists the DAG
    "castex.eval.library": 2,  # `castex eval`: the evaluate stage over a library
    # 3: Prefect flows
    "castex_flows": 3,
    # 4: the front ends
    "castex.api": 4, "castex.cli": 4, "castex.doctor": 4,
    "castex.commands": 4, "castex.render_command": 4,  # what the CLI's commands do (render: through the stages)
    "castex": 4,  # the package itself: `castex.texture(...)` is castex.api, loaded on first use
}
# Known upward imports still to be moved down (each named; the list may only shrink). None are left: the last
# one, interrupt → export.manifest, went when the API started passing the manifest writer in (guarded_run).
KNOWN_UPWARD: set[tuple[str, str]] = set()


def modules() -> dict[str, Path]:
    out = {}
    for base, name in (("castex", "castex"), ("flows", "castex_flows")):
        for p in (ROOT / base).rglob("*.py"):
            parts = [name, *p.relative_to(ROOT / base).with_suffix("").parts]
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = p
    return out


def _targets(mod: str, node: ast.AST, is_pkg: bool, mods: dict) -> list[str]:
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    if isinstance(node, ast.ImportFrom):
        if node.level:
            base = mod.split(".") if is_pkg else mod.split(".")[:-1]
            base = base[: len(base) - (node.level - 1)]
            target = ".".join(base + ([node.module] if node.module else []))
        else:
            target = node.module or ""
        subs = [f"{target}.{a.name}" for a in node.names]
        # `from castex import manifest` depends on the module castex.manifest, not on the package's __init__
        return subs if all(t in mods for t in subs) else [target] + subs
    if (isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", "")) == "import_module"
            and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
        return [node.args[0].value]
    return []


def graph():
    """(edges {(a, b)}, function-level imports [(module, target, line, source line)])."""
    mods = modules()
    edges, local = set(), []
    for mod, path in mods.items():
        source = path.read_text(encoding="utf-8")
        lines = source.splitlines()
        tree = ast.parse(source)
        in_function = {id(n) for fn in ast.walk(tree) if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef))
                       for n in ast.walk(fn)}
        for node in ast.walk(tree):
            for t in _targets(mod, node, path.name == "__init__.py", mods):
                while t and t not in mods:
                    t = t.rsplit(".", 1)[0] if "." in t else ""
                if t and t != mod and not mod.startswith(t + "."):
                    edges.add((mod, t))
                    if id(node) in in_function:
                        end = getattr(node, "end_lineno", node.lineno)
                        local.append((mod, t, node.lineno, " ".join(lines[node.lineno - 1:end])))
    return edges, local


def cycles(edges) -> list[list[str]]:
    """Strongly connected groups of more than one module (iterative Tarjan)."""
    succ: dict[str, list[str]] = {}
    for a, b in edges:
        succ.setdefault(a, []).append(b)
        succ.setdefault(b, [])
    index, low, on, stack, out, counter = {}, {}, set(), [], [], [0]
    for root in succ:
        if root in index:
            continue
        work = [(root, iter(succ[root]))]
        index[root] = low[root] = counter[0]
        counter[0] += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter[0]
                    counter[0] += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(succ[w])))
                    break
                if w in on:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on.discard(w)
                        comp.append(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        out.append(sorted(comp))
    return out


def layer(mod: str) -> int:
    best = max((p for p in LAYERS if mod == p or mod.startswith(p + ".")), key=len)
    return LAYERS[best]


def test_cycle_finder_finds_a_planted_cycle():
    """The checks below can fail: a planted 3-cycle and a self-contained chain."""
    assert cycles({("a", "b"), ("b", "c"), ("c", "a"), ("c", "d")}) == [["a", "b", "c"]]
    assert cycles({("a", "b"), ("b", "c")}) == []


def test_no_import_cycles():
    edges, _ = graph()
    assert len(edges) > 300  # the graph was read (castex has ~400 import edges)
    assert cycles(edges) == []


def test_function_level_imports_are_marked_lazy_and_few():
    _, local = graph()
    unmarked = [f"{m}:{line}: {text.strip()}" for m, _, line, text in local if "# lazy:" not in text]
    assert not unmarked, "function-level imports of castex's own modules need a `# lazy: <reason>` " \
                         "(or move them to module level):\n" + "\n".join(unmarked)
    assert len(local) <= MAX_FUNCTION_LEVEL, f"{len(local)} function-level imports (at most {MAX_FUNCTION_LEVEL})"


def test_lower_layers_never_import_higher_ones():
    edges, _ = graph()
    upward = {(a, b) for a, b in edges if layer(a) < layer(b)}
    known = {(a, b) for a, b in upward for ka, kb in KNOWN_UPWARD
             if (a == ka or a.startswith(ka + ".")) and (b == kb or b.startswith(kb + "."))}
    assert upward - known == set(), "\n".join(f"{a} (layer {layer(a)}) imports {b} (layer {layer(b)})"
                                               for a, b in sorted(upward - known))
    gone = {(ka, kb) for ka, kb in KNOWN_UPWARD if not any((a == ka or a.startswith(ka + ".")) and
                                                           (b == kb or b.startswith(kb + ".")) for a, b in upward)}
    assert not gone, f"KNOWN_UPWARD lists imports that are gone: remove {sorted(gone)} from the list"


def test_builtin_stage_plugins_name_every_dag_node():
    """castex.plugins.builtin writes the node names out (it may not import the stages): same list, same order."""
    from castex.plugins.builtin import STAGE_NODES
    from castex.stages.dag import STAGES

    assert STAGE_NODES == tuple(STAGES)
