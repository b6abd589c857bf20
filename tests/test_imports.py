"""The packages' import structure: no cycles between modules, every import inside a
function says why it is deferred, and the light entry points stay light."""

import ast
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("mmflow_data", "diff_model", "pipelines")
#: Modules that take seconds to import; the data CLI and the report renderer leave them out.
HEAVY = ("torch", "matplotlib", "open3d", "trimesh", "smplx")


def module_name(path: Path) -> str:
    parts = path.relative_to(REPO).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def project_modules() -> dict[str, Path]:
    return {module_name(p): p for pkg in PACKAGES for p in sorted((REPO / pkg).rglob("*.py"))}


def imported_names(node: ast.Import | ast.ImportFrom, module: str, is_package: bool) -> list[str]:
    """The absolute module names an import statement reads (``from . import x`` reads
    the package and, if it is one, the submodule x)."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    base = node.module or ""
    if node.level:
        package = module.split(".") if is_package else module.split(".")[:-1]
        package = package[: len(package) - (node.level - 1)]
        base = ".".join(package + ([base] if base else []))
    return [base] + [f"{base}.{a.name}" for a in node.names]


def import_nodes(path: Path, deferred: bool = False) -> list[ast.Import | ast.ImportFrom]:
    """The import statements of a module that run at import time (module level, including
    inside module-level if/try blocks, not inside functions or classes); with
    ``deferred``, those inside functions and classes too."""
    nodes, stack = [], list(ast.parse(path.read_text()).body)
    while stack:
        node = stack.pop()
        if not deferred and isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            continue
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            nodes.append(node)
        stack.extend(ast.iter_child_nodes(node))
    return nodes


def module_level_graph(deferred: bool = False) -> dict[str, set[str]]:
    """module -> the project modules it imports at import time (``import_nodes``); with
    ``deferred``, also those imported inside functions and classes."""
    modules = project_modules()
    graph = {}
    for name, path in modules.items():
        edges = set()
        for node in import_nodes(path, deferred):
            edges |= {m for m in imported_names(node, name, path.name == "__init__.py") if m in modules}
        graph[name] = edges - {name}
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle as a list of modules, or None (depth-first search)."""
    state: dict[str, int] = {}
    path: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        path.append(m)
        for n in sorted(graph.get(m, ())):
            if state.get(n) == 1:
                return path[path.index(n) :] + [n]
            if n not in state and (found := visit(n)):
                return found
        path.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state and (found := visit(m)):
            return found
    return None


def test_cycle_finder_sees_a_planted_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set(), "c": {"a", "b"}}) is None


def test_no_import_cycles():
    graph = module_level_graph()
    assert "pipelines.study.factors" in graph["pipelines.study.render"]  # the graph sees relative imports
    assert find_cycle(graph) is None


#: diff_model's layers, lowest first. A module imports from its own layer or lower ones only,
#: deferred imports included, so that data flows one way: configuration, samples and batches,
#: the flow-matching path and solver, the networks, the predictors, their scoring, training,
#: and the command line on top.
DIFF_MODEL_LAYERS = (
    ("config",),
    ("data",),
    ("flow_matching",),
    ("model",),
    ("predict",),
    ("evaluation",),
    ("training",),
    ("cli", "launch"),
)


def layer_of(module: str) -> int | None:
    """The index in DIFF_MODEL_LAYERS of a diff_model module (None for the package itself)."""
    parts = module.split(".")
    if parts[0] != "diff_model" or len(parts) == 1:
        return None
    return next(i for i, names in enumerate(DIFF_MODEL_LAYERS) if parts[1] in names)


def upward_imports(graph: dict[str, set[str]]) -> list[str]:
    """'a -> b' for every diff_model module a that imports b of a higher layer."""
    out = []
    for a, deps in sorted(graph.items()):
        for b in sorted(deps):
            la, lb = layer_of(a), layer_of(b)
            if la is not None and lb is not None and lb > la:
                out.append(f"{a} -> {b}")
    return out


def test_diff_model_imports_only_downwards():
    graph = module_level_graph(deferred=True)
    assert {m for m in graph if m.startswith("diff_model.")} >= {"diff_model.model.network", "diff_model.training.loop"}
    assert "diff_model.model.network" in graph["diff_model.predict.predictors"]  # the graph sees these imports
    assert upward_imports(graph) == []


def test_the_layer_check_sees_a_planted_upward_import():
    planted = {"diff_model.model.network": {"diff_model.evaluation.metrics", "diff_model.data.batch"}}
    assert upward_imports(planted) == ["diff_model.model.network -> diff_model.evaluation.metrics"]


def deferred_imports_without_reason(path: Path) -> list[int]:
    """Lines of function-level imports with no ``# deferred:`` comment on the line before
    them or on an import just before them (one reason covers a block of imports)."""
    lines = path.read_text().splitlines()
    tree = ast.parse("\n".join(lines))
    bad = []
    for fn in ast.walk(tree):
        if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            continue
        for node in ast.walk(fn):
            if not isinstance(node, (ast.Import, ast.ImportFrom)):
                continue
            i = node.lineno - 2
            while i >= 0 and (lines[i].strip().startswith(("import ", "from ")) or not lines[i].strip()):
                i -= 1
            above = lines[i].strip() if i >= 0 else ""
            if not (above.startswith("# deferred:") or "# deferred:" in lines[node.lineno - 1]):
                bad.append(node.lineno)
    return bad


def test_every_function_level_import_says_why():
    bad = {
        str(p.relative_to(REPO)): lines
        for p in project_modules().values()
        if (lines := deferred_imports_without_reason(p))
    }
    assert not bad, f"function-level imports without a '# deferred:' reason: {bad}"


#: The entry points that must stay light: the data CLI and the report renderer.
LIGHT_ENTRY_POINTS = ("mmflow_data.cli", "pipelines.report")


def test_light_entry_points_import_no_heavy_module():
    # one fresh interpreter imports them in turn and names, after each, the heavy modules loaded so far: the first
    # entry point that loads one is the one named (a second interpreter per entry point costs 3-6 s for the same)
    code = (
        "import importlib, sys\n"
        f"for m in {LIGHT_ENTRY_POINTS!r}:\n"
        "    importlib.import_module(m)\n"
        f"    print(m + ':' + ' '.join(h for h in {HEAVY!r} if h in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, check=True)
    loaded = dict(line.split(":", 1) for line in out.stdout.splitlines())
    assert list(loaded) == list(LIGHT_ENTRY_POINTS)
    for module in LIGHT_ENTRY_POINTS:
        assert loaded[module] == "", f"importing {module} loads {loaded[module]}"


def is_render_module(module: str) -> bool:
    """The torch-free half of a recipe: the report renderer and every ``render*`` module."""
    return module.startswith("pipelines.") and (
        module.rsplit(".", 1)[-1].startswith("render") or module in ("pipelines.report", "pipelines.report_blocks")
    )


def imports_torch(path: Path, module: str) -> bool:
    """Whether a module imports torch at import time (``import_nodes``)."""
    names = (n for node in import_nodes(path) for n in imported_names(node, module, path.name == "__init__.py"))
    return any(n == "torch" or n.startswith("torch.") for n in names)


def render_faults(graph: dict[str, set[str]], loads_torch: set[str], defers: set[str]) -> list[str]:
    """Why each render module is not torch-free: it defers an import (a render module
    needs none), or a module it reaches at import time imports torch."""
    faults = [f"{m} defers an import" for m in sorted(defers) if is_render_module(m)]
    for module in sorted(m for m in graph if is_render_module(m)):
        reached, stack = set(), [module]
        while stack:
            m = stack.pop()
            if m not in reached:
                reached.add(m)
                stack.extend(graph.get(m, ()))
        faults += [f"{module} reaches {m}, which imports torch" for m in sorted(reached & loads_torch)]
    return faults


def test_render_modules_never_import_torch():
    modules = project_modules()
    graph = module_level_graph()
    loads_torch = {m for m, p in modules.items() if imports_torch(p, m)}
    defers = {m for m, p in modules.items() if is_render_module(m) and has_inner_import(p)}
    assert {"pipelines.benchmark.render", "pipelines.demo.render", "pipelines.study.render"} <= set(
        filter(is_render_module, graph)
    )
    assert "diff_model.data.pairs" in loads_torch  # the check sees torch where it is imported
    assert render_faults(graph, loads_torch, defers) == []


def test_the_render_check_sees_a_planted_torch_import():
    graph = {
        "pipelines.x.render": {"pipelines.x.plan"},
        "pipelines.x.plan": {"pipelines.x.run"},
        "pipelines.x.run": set(),
    }
    assert render_faults(graph, {"pipelines.x.run"}, set()) == [
        "pipelines.x.render reaches pipelines.x.run, which imports torch"
    ]
    assert render_faults({"pipelines.x.render": set()}, set(), {"pipelines.x.render"}) == [
        "pipelines.x.render defers an import"
    ]


def has_inner_import(path: Path) -> bool:
    """Whether a module imports anything inside a function or class."""
    return len(import_nodes(path, deferred=True)) > len(import_nodes(path))
