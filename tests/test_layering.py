"""The import graph of the package is the layering of docs/DESIGN.md §3: no cycles (counting imports
inside functions), and no module imports a layer above it."""
from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("neurocs", "stage1_shape", "stage2_labels", "stage3_student", "stage4_localize")
TOP = {"neurocs.run.cli", "neurocs.run.distributed", "neurocs.run.ablate", "neurocs.reports.report",
       "neurocs.reports.results"}     # entry points, experiments, the documents written from them
# what a stage may import of an earlier stage: the model definition it loads (and its renderer)
# the core's subpackages, bottom (1) to top (docs/DESIGN.md §3); the root package (__version__) is below all
LAYERS = {"neurocs": 0, "utils": 1, "geometry": 2, "configs": 2, "data": 3, "viz": 3, "charts": 3, "evaluation": 4,
          "synth": 5, "train": 5, "run": 6, "reports": 7}
EARLIER_STAGE_OK = {"stage2_labels": {"stage1_shape.checkpoint", "stage1_shape.model", "stage1_shape.render",
                                      "stage1_shape.encoder_input"},
                    "stage4_localize": {"stage3_student.model"}}


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for p in (REPO / pkg).rglob("*.py"):
            parts = p.relative_to(REPO).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = p
    return out


def import_graph() -> dict[str, set[str]]:
    """module -> the package modules it imports anywhere in its file (module level or in functions)."""
    mods = _modules()
    graph: dict[str, set[str]] = {}
    for name, path in mods.items():
        deps: set[str] = set()
        pkg = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    base = ".".join(pkg.split(".")[: len(pkg.split(".")) - node.level + 1] + ([base] if base else []))
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in mods else base for a in node.names]
            else:
                continue
            for t in targets:
                while t and t not in mods:          # a.b.c -> the deepest package module named
                    t = t.rpartition(".")[0]
                if t and t != name:
                    deps.add(t)
        graph[name] = deps
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out, n = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = n[0]
        n[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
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
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def _stage(m: str) -> str | None:
    top = m.split(".")[0]
    return top if top.startswith("stage") else None


def test_import_graph_has_no_cycles():
    assert _cycles(import_graph()) == []


def test_no_module_imports_a_layer_above_it():
    graph = import_graph()
    bad = []
    for m, deps in graph.items():
        for d in deps:
            if m.startswith("neurocs") and _stage(d):
                bad.append(f"{m} -> {d}: the core imports no stage (stages are found through entry points)")
            if d in TOP and m not in TOP:
                bad.append(f"{m} -> {d}: only the top layer imports the CLI, the worker, ablate and report")
            if d == "neurocs.run.pipeline" and m not in TOP:
                bad.append(f"{m} -> {d}: stages and the core below the pipeline use neurocs.run.stage, not the pipeline")
            if _stage(m) and _stage(d) and _stage(m) != _stage(d):
                if _stage(d) > _stage(m) or d not in EARLIER_STAGE_OK.get(_stage(m), set()):
                    bad.append(f"{m} -> {d}: a stage imports only the model definition of an earlier stage")
    for leaf, allowed in (("neurocs.train.collective", set()), ("neurocs.run.stage", {"neurocs.train.collective", "neurocs.run.config"}),
                          ("neurocs.train.training", {"neurocs.train.collective", "neurocs.utils.atomic", "neurocs.utils.errors"}),
                          ("neurocs.utils.errors", set())):
        extra = graph[leaf] - allowed
        if extra:
            bad.append(f"{leaf} imports {sorted(extra)} (allowed: {sorted(allowed)})")
    assert not bad, "\n".join(sorted(bad))


def _topic(m: str) -> str:
    parts = m.split(".")
    return parts[1] if len(parts) > 1 else "neurocs"


def test_core_subpackages_import_only_lower_layers():
    graph = import_graph()
    topics = {_topic(m) for m in graph if m.startswith("neurocs")}
    assert topics == set(LAYERS), sorted(topics ^ set(LAYERS))        # every subpackage has a layer
    bad = [f"{m} -> {d}: {_topic(m)} (layer {LAYERS[_topic(m)]}) imports {_topic(d)} (layer {LAYERS[_topic(d)]})"
           for m, deps in graph.items() if m.startswith("neurocs") and m not in TOP
           for d in deps if d.startswith("neurocs") and _topic(d) != _topic(m) and LAYERS[_topic(d)] >= LAYERS[_topic(m)]]
    assert not bad, "\n".join(sorted(bad))
    # not vacuous: the report sits above the run machinery, which sits above the training layer
    assert any(_topic(d) == "run" for d in graph["neurocs.reports.reporting"])
    assert any(_topic(d) == "train" for d in graph["neurocs.run.pipeline"])


def test_the_graph_sees_imports_inside_functions():
    """The checks above are not vacuous: a function-level import counts, and a cycle is found."""
    g = import_graph()
    assert "neurocs.run.cli" in g["neurocs.run.distributed"] and "neurocs.run.pipeline" in g["neurocs.run.cli"]
    assert "stage1_shape.render" in g["stage2_labels.render_labels"]          # imported inside a function
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_stage4_variants_depend_on_the_calibration_not_on_the_analysis():
    """The variant definitions (mutation-tested on their own) reach neither the error analysis nor the
    drivers' I/O, directly or through what they import."""
    g = import_graph()
    seen, todo = set(), ["stage4_localize.variants"]
    while todo:
        m = todo.pop()
        for d in g.get(m, ()):
            if d not in seen:
                seen.add(d)
                todo.append(d)
    assert "stage4_localize.calibration" in seen
    assert not seen & {"stage4_localize.analysis", "stage4_localize.sources", "stage4_localize.driver"}, sorted(seen)
