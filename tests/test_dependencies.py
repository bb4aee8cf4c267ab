"""The package's dependency rule, read from its import statements (ast): data flows one way.

points -> voxels -> network -> local map -> planner -> controller -> physics -> metrics. ``geometry``, ``runtime``
and ``stats`` (bootstrap intervals) are the base every part may use; the completion networks (``ssc``), the
planner (``planning``), the simulator (``sim``) and the local map (``mapping``) need none of each other; only the
closed loop (``loop``) and the evaluation (``evaluation``) join them. The batch planning experiments
(``experiments``) use the planner and, to read SemanticKITTI voxel files, ``ssc.kitti``: no simulator or loop
(recorded closed-loop problems reach them as a ``.npz`` file, ``planning.problem_sets.save_problems``, and tuned
planner parameters reach the loop as ``planning.config_paths.save_tuned``'s JSON). Developer tools (``devtools``) and the command lines (train.py,
rollout.py) are imported by nothing in the package. No import cycle between modules either.
"""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "omega_jax"

BASE = {"geometry", "runtime", "stats"}
ALLOWED = {  # subpackage -> the subpackages it may import
    "geometry": set(),
    "runtime": set(),
    "stats": set(),
    "ssc": BASE,
    "planning": BASE,
    "sim": BASE,
    "mapping": BASE,
    "loop": BASE | {"ssc", "planning", "sim", "mapping"},
    "evaluation": BASE | {"ssc", "planning", "sim", "mapping", "loop"},
    "experiments": BASE | {"planning", "ssc"},
    "devtools": BASE | {"ssc", "planning", "sim", "mapping", "loop", "evaluation", "experiments"},
}
SCRIPTS = ("train", "rollout")


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> set[str]:
    """Every module an import statement of ``path`` names (``from a import b`` names a.b when b is a module)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module)
            out |= {f"{node.module}.{alias.name}" for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            raise AssertionError(f"{path}: relative import; the package uses absolute ones")
    return out


def _graph() -> dict[str, set[str]]:
    modules = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    return {name: {m for m in _imports(path) if m in modules or m.split(".")[0] in SCRIPTS}
            for name, path in modules.items()}


GRAPH = _graph()


def _subpackage(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 2 or (len(parts) == 2 and (PACKAGE / parts[1]).is_dir()) else None


def test_every_module_lives_in_a_subpackage_with_a_public_api():
    loose = [p.name for p in PACKAGE.glob("*.py") if p.name != "__init__.py"]
    assert not loose, f"modules outside the subpackages: {loose}"
    assert set(ALLOWED) == {p.name for p in PACKAGE.iterdir() if (p / "__init__.py").exists()}
    for path in PACKAGE.rglob("*.py"):
        tree = ast.parse(path.read_text())
        names = [t.id for node in tree.body if isinstance(node, ast.Assign) for t in node.targets
                 if isinstance(t, ast.Name)]  # fmt: skip
        assert "__all__" in names, f"{path.relative_to(ROOT)} has no __all__"


@pytest.mark.parametrize("module", sorted(GRAPH))
def test_imports_follow_the_dependency_rule(module):
    own = _subpackage(module)
    for target in GRAPH[module]:
        assert target.split(".")[0] not in SCRIPTS, f"{module} imports the command line {target}"
        other = _subpackage(target)
        if own is None or other is None or other == own:
            continue
        assert other in ALLOWED[own], f"{module} imports {target}: {own} may import only {sorted(ALLOWED[own])}"


def test_no_import_cycles():
    # Only statements at a module's top level run at import; a cycle through them breaks imports in some order.
    top = {}
    for name in GRAPH:
        path = PACKAGE.joinpath(*name.split(".")[1:])
        path = path / "__init__.py" if path.is_dir() else path.with_suffix(".py")
        tree = ast.parse(path.read_text())
        found = set()
        for node in tree.body:
            if isinstance(node, ast.ImportFrom) and node.module:
                found |= {node.module} | {f"{node.module}.{a.name}" for a in node.names}
            elif isinstance(node, ast.Import):
                found |= {a.name for a in node.names}
        # A package's __init__ importing its own modules is how it re-exports them, not a cycle.
        top[name] = {m for m in found if m in GRAPH and m != name and not (name.count(".") == 1 and
                                                                           m.startswith(name + "."))}
    state = {}

    def visit(node, stack):
        state[node] = "open"
        for nxt in sorted(top[node]):
            if nxt.count(".") == 1 and node.startswith(nxt + "."):
                continue  # a module importing a sibling through its own package's name
            if state.get(nxt) == "open":
                raise AssertionError("import cycle: " + " -> ".join(stack[stack.index(nxt):] + [nxt]))
            if nxt not in state:
                visit(nxt, stack + [nxt])
        state[node] = "done"

    for name in sorted(top):
        if name not in state:
            visit(name, [name])


def test_test_files_have_unique_names():
    """pytest imports test files by their base name (no packages under tests/), so two test_x.py in different
    folders make one of them fail to collect."""
    names = [p.name for p in (ROOT / "tests").rglob("test_*.py")]
    repeated = sorted({n for n in names if names.count(n) > 1})
    assert not repeated, f"test files with the same name in different folders: {repeated}"
