"""The dependency rule of docs/design.md, checked on the source: every import of
``superfusion.<component>`` (at module level and inside functions, absolute and relative)
in the library packages must follow an arrow of ``ARROWS``, directly or through other
components (cli may import what jobs may). The checker itself is tested on planted files."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: what each component imports directly (docs/design.md, "Dependency rule")
ARROWS = {
    "cli": ("jobs", "service"),
    "jobs": ("export", "evaluation", "datasets", "postprocess", "runtime"),
    "service": ("postprocess",),
    "evaluation": ("postprocess", "datasets", "runtime"),
    "export": ("datasets",),
    "datasets": ("runtime",),
    "postprocess": ("runtime",),
    "runtime": (),
}
#: components whose imports of ``export`` (torch) must sit inside functions, so that
#: importing them loads no torch (jobs imports export only for training / benchmark arms)
LAZY_EXPORT = ("jobs",)


def allowed(arrows: dict[str, tuple[str, ...]] = ARROWS) -> dict[str, set[str]]:
    """Each component's importable components: what the arrows reach, itself included."""
    out = {}
    for comp in arrows:
        seen, todo = {comp}, [comp]
        while todo:
            for nxt in arrows[todo.pop()]:
                if nxt not in seen:
                    seen.add(nxt)
                    todo.append(nxt)
        out[comp] = seen
    return out


def imported_components(path: Path, root: Path = ROOT) -> list[tuple[int, str, bool]]:
    """(line, component, inside a function) of every ``superfusion.<component>`` import of
    a source file under ``root`` (relative imports resolved against the file's package)."""
    rel = path.relative_to(root)
    package = ["superfusion", *rel.parts[:-1]]
    tree = ast.parse(path.read_text(), str(path))
    found = []

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inner = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            if isinstance(child, ast.Import):
                names = [a.name for a in child.names]
            elif isinstance(child, ast.ImportFrom) and child.level:
                base = package[:len(package) - (child.level - 1)]
                names = [".".join(base + ([child.module] if child.module else []))]
            elif isinstance(child, ast.ImportFrom):
                names = [child.module or ""]
            else:
                names = []
            for name in names:
                parts = name.split(".")
                if parts[0] == "superfusion" and len(parts) > 1:
                    found.append((getattr(child, "lineno", 0), parts[1], inner))
            visit(child, inner)

    visit(tree, False)
    return found


def violations(root: Path = ROOT, arrows: dict[str, tuple[str, ...]] = ARROWS) -> list[str]:
    """One line per import against the rule: ``file:line: from -> to`` and why."""
    ok = allowed(arrows)
    out = []
    for comp in arrows:
        for path in sorted((root / comp).rglob("*.py")):
            for line, target, in_function in imported_components(path, root):
                where = f"{path.relative_to(root)}:{line}: {comp} -> {target}"
                if target not in ok:
                    out.append(f"{where} (not a component of the rule)")
                elif target not in ok[comp]:
                    out.append(f"{where} (allowed from {comp}: {', '.join(sorted(ok[comp]))})")
                elif comp in LAZY_EXPORT and target == "export" and not in_function:
                    out.append(f"{where} (at module level: {comp} imports export inside functions only)")
    return out


def test_every_import_follows_the_dependency_rule():
    bad = violations()
    assert not bad, "imports against docs/design.md's dependency rule:\n" + "\n".join(bad)


def test_the_rule_reaches_what_docs_design_draws():
    ok = allowed()
    assert ok["runtime"] == {"runtime"}
    assert ok["postprocess"] == {"postprocess", "runtime"}
    assert ok["service"] == {"service", "postprocess", "runtime"}
    assert ok["export"] == {"export", "datasets", "runtime"}
    assert ok["jobs"] == {"jobs", "export", "evaluation", "datasets", "postprocess", "runtime"}
    assert ok["cli"] == set(ARROWS)
    assert "service" not in ok["jobs"] and "evaluation" not in ok["export"]


def _plant(root: Path, rel: str, text: str) -> None:
    p = root / rel
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(text)


@pytest.mark.parametrize("rel, text, arrow", [
    ("jobs/a.py", "from superfusion.service.app import create_app\n", "jobs/a.py:1: jobs -> service"),
    ("postprocess/b.py", "import os\n\n\ndef f():\n    import superfusion.datasets.nuscenes\n",
     "postprocess/b.py:5: postprocess -> datasets"),
    ("runtime/c.py", "from superfusion.postprocess import formats\n", "runtime/c.py:1: runtime -> postprocess"),
    ("runtime/sub/d.py", "from ...service import app\n", "runtime/sub/d.py:1: runtime -> service"),
    ("export/e.py", "def f():\n    from superfusion.evaluation.report import write_report\n",
     "export/e.py:2: export -> evaluation"),
    ("jobs/f.py", "from superfusion.export.model import build_model\n", "jobs/f.py:1: jobs -> export"),
    ("service/g.py", "from superfusion.nowhere import x\n", "service/g.py:1: service -> nowhere"),
])
def test_the_checker_names_a_planted_bad_import(tmp_path, rel, text, arrow):
    _plant(tmp_path, rel, text)
    _plant(tmp_path, "cli/fine.py", "from superfusion.jobs.batch import predict_dataset\n"
                                    "from superfusion.service.app import create_app\n")
    _plant(tmp_path, "jobs/fine.py", "def f():\n    from superfusion.export.model import build_model\n"
                                     "    from . import batch\n")
    bad = violations(tmp_path)
    assert len(bad) == 1 and bad[0].startswith(arrow), bad


def test_relative_imports_resolve_to_their_package(tmp_path):
    _plant(tmp_path, "datasets/sim/x.py", "from . import rig\nfrom .. import nuscenes\nfrom ...runtime import grid\n")
    found = imported_components(tmp_path / "datasets" / "sim" / "x.py", tmp_path)
    assert [c for _, c, _ in found] == ["datasets", "datasets", "runtime"]
    assert violations(tmp_path) == []
