"""The import structure, read from the code (ast): shared modules at the bottom, the five stages above them in
pipeline order, baselines/ and scripts/ on top. A module imports only modules below it (scripts/ may also
import each other), and nothing imports in a circle. Imports inside functions count, and so does
`importlib.import_module("<name>")` with a literal name."""

from __future__ import annotations

import ast

from helpers import REPO

SHARED = ["goskill_utils", "goskill_env", "goskill_report", "goskill_nn", "goskill_run"]
STAGES = ["collect_sac", "extract_skills", "train_policy", "evaluate", "finetune_ml45"]


def project_modules() -> dict[str, object]:
    """module name (`train_policy`, `baselines.harmodt`, `scripts.report`) -> its file."""
    files = [*REPO.glob("*.py"), *(REPO / "baselines").glob("*.py"), *(REPO / "scripts").glob("*.py")]
    mods = {}
    for f in files:
        rel = f.relative_to(REPO).with_suffix("")
        name = ".".join(rel.parts)
        if name.endswith("__init__"):
            continue
        mods[name] = f
    return mods


def level(name: str) -> int:
    """Height in the structure: shared modules 0-4, stages 10-14, baselines 20, scripts 30."""
    if name in SHARED:
        return SHARED.index(name)
    if name in STAGES:
        return 10 + STAGES.index(name)
    if name.startswith("baselines."):
        return 20
    if name.startswith("scripts."):
        return 30
    raise AssertionError(f"{name}: a module this test does not place; add it to SHARED or STAGES")


def imports_of(path, mods: dict) -> set[str]:
    """The project modules a file imports (statically, or by importlib with a literal name)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    found = set()

    def add(name: str) -> None:
        for cand in (name, name.rsplit(".", 1)[0]):  # `from scripts.bench_bf16 import x`, `from scripts import report`
            if cand in mods:
                found.add(cand)
                return

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                add(a.name)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            for a in node.names:
                add(f"{node.module}.{a.name}")
            add(node.module)
        elif isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", None)) in (
            "import_module",
            "__import__",
        ):
            if node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str):
                add(node.args[0].value)
    return found


def graph() -> dict[str, set[str]]:
    mods = project_modules()
    return {name: imports_of(path, mods) - {name} for name, path in mods.items()}


def test_every_module_imports_only_below_itself():
    bad = []
    for name, deps in sorted(graph().items()):
        for dep in sorted(deps):
            lateral_script = name.startswith("scripts.") and dep.startswith("scripts.")
            if level(dep) >= level(name) and not lateral_script:
                bad.append(f"{name} imports {dep}, which is not below it")
    assert not bad, "\n".join(bad)


def test_no_import_circle():
    g = graph()
    state: dict[str, int] = {}  # 1 on the stack, 2 done

    def visit(n: str, stack: list[str]) -> None:
        state[n] = 1
        for d in sorted(g[n]):
            if state.get(d) == 1:
                raise AssertionError("import circle: " + " -> ".join([*stack[stack.index(d) :], d]))
            if d not in state:
                visit(d, [*stack, d])
        state[n] = 2

    for n in sorted(g):
        if n not in state:
            visit(n, [n])


def test_the_stages_read_the_shared_modules():
    """The test reads imports at all: every stage imports goskill_utils, and train_policy imports stage 2."""
    g = graph()
    assert all("goskill_utils" in g[s] for s in STAGES)
    assert "extract_skills" in g["train_policy"] and "scripts.bench_bf16" in g["scripts.bench_speed"]
