"""docs/architecture.md is the map of the house: every module of forcelang/ is in it, with its job, and the layering
it states (a module imports only modules listed before it) holds."""

from __future__ import annotations

import ast
import re
from conftest import REPO

DOC = (REPO / "docs" / "architecture.md").read_text(encoding="utf-8")
FLOOR = {"forcelang.vocab", "forcelang.io", "forcelang.progress"}


def listed_modules() -> list[str]:
    """The module column of the doc's module table, in order, as dotted names."""
    paths = re.findall(r"^\| `(forcelang/[\w/]+\.py)` \| \S", DOC, flags=re.MULTILINE)
    return [p.removesuffix(".py").removesuffix("/__init__").replace("/", ".") for p in paths]


def package_modules() -> set[str]:
    root = REPO / "forcelang"
    return {".".join(("forcelang", *p.relative_to(root).with_suffix("").parts)).removesuffix(".__init__")
            for p in root.rglob("*.py")}


def imports(module: str) -> set[str]:
    """The forcelang modules ``module`` imports (``from forcelang.x import y`` counts x, or x.y when y is one)."""
    path = REPO / (module.replace(".", "/") + ".py")
    if not path.exists():
        path = REPO / module.replace(".", "/") / "__init__.py"
    known, found = package_modules(), set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        names = []
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        found |= {n for n in names if n in known and n != module}
    return found


def test_every_module_is_listed_once_with_its_job():
    listed = listed_modules()
    assert len(listed) == len(set(listed))
    assert set(listed) == package_modules(), "docs/architecture.md's module table and forcelang/ differ"


def test_modules_import_only_modules_listed_before_them():
    order = {m: i for i, m in enumerate(listed_modules())}
    upward = [(m, dep) for m in order for dep in imports(m)
              if dep not in FLOOR and order[dep] > order[m] and not m.startswith(dep + ".")]
    # a package's __init__ re-exporting its own modules is not an upward import
    upward = [(m, dep) for m, dep in upward if not dep.startswith(m + ".")]
    assert upward == [], f"imports of modules listed later: {upward}"


def test_every_stage_script_is_in_the_data_flow():
    diagram = DOC.split("```")[1]
    stages = sorted(p.stem for p in (REPO / "stages").glob("*.py") if p.stem != "__init__")
    assert len(stages) == 10
    missing = [s for s in stages if not re.search(rf"\b{s}(\b|_\{{b,s\}})", diagram)]
    assert missing == [], f"stages missing from the data-flow diagram: {missing}"


def module_file(module: str) -> str:
    path = module.replace(".", "/")
    return f"{path}/__init__.py" if (REPO / path).is_dir() else f"{path}.py"


def import_closure(start: str, *, exempt: set[str]) -> set[str]:
    """Every forcelang module ``start`` reaches through its imports (function-level ones included), not going
    through the ``exempt`` ones."""
    seen, todo = set(), [start]
    while todo:
        module = todo.pop()
        if module not in seen and module not in exempt:
            seen.add(module)
            todo.extend(imports(module) if module.startswith("forcelang") else stage_imports(module))
    return seen


def stage_imports(module: str) -> set[str]:
    known, found = package_modules(), set()
    for node in ast.walk(ast.parse((REPO / module_file(module)).read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("forcelang"):
            found |= {n for n in [node.module] + [f"{node.module}.{a.name}" for a in node.names] if n in known}
    return found


def test_every_stage_depends_on_all_the_library_code_it_runs():
    """DVC reruns a stage when a dep changes: a module a stage imports but does not list would leave its outputs
    stale. Exempt: forcelang/tracking.py (it logs, it changes no output) and the package's __init__ (its version)."""
    import yaml

    stages = yaml.safe_load((REPO / "dvc.yaml").read_text())["stages"]
    missing = {}
    for name, stage in stages.items():
        script = re.search(r"-m (stages\.\w+)", stage["cmd"]).group(1)
        deps = [d for d in stage["deps"] if isinstance(d, str) and d.startswith("forcelang")]
        reached = import_closure(script, exempt={"forcelang.tracking", "forcelang"})
        needed = {module_file(m) for m in reached if m.startswith("forcelang")}
        uncovered = sorted(f for f in needed if not any(f == d or f.startswith(d.rstrip("/") + "/") for d in deps))
        if uncovered:
            missing[name] = uncovered
    assert missing == {}, f"dvc.yaml deps lack modules the stage imports: {missing}"
