"""One class table (runtime.types.CLASS_TABLE) and one BEV extent (runtime.grid.X_RANGE,
Y_RANGE, INTERVALS_M): the places that need them read them, and no other library module
spells them again.

The scan reads the code (its syntax tree: docstrings and comments may name the classes
and the 90 m), and flags in every module of the library packages:
- a tuple / list / set of two or more class names, or a string (not a docstring) naming
  two or more of the map element classes (an error text, a description);
- a tuple of the extent's numbers ((0, 90), (-15, 15), (0, 90, -15, 15), a box
  (0, -15, 90, 15), the interval edges (0, 30, 60, 90), (30, 60), (60, 90), (30, 60, 90)),
  a call with the box's four numbers, a comparison with 90 or 15, and 90 in arithmetic;
- a tuple of len(CLASSES) numbers bound to a name about classes, ``nargs=len(CLASSES)``
  for a flag about classes (per-class values written out), and a class's id written out
  (``BOUNDARY = 3``).
``ALLOWED`` lists, with the reason, what is legitimately something else.
"""
from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

from superfusion.runtime import grid as G
from superfusion.runtime import types as T

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("runtime", "postprocess", "datasets", "evaluation", "export", "service", "jobs", "cli")
SOURCES = {"runtime/types.py", "runtime/grid.py"}  # the single sources themselves

#: (path, a piece of the flagged line) -> why it is not the class table / the extent
ALLOWED = {
    ("evaluation/fidelity.py", 'CLASS_NAMES = ("divider", "ped_crossing", "boundary")'):
        "the paper's table columns (data about the paper, checked against the class table at import)",
    ("evaluation/realism.py", "BANDS_M = ((10.0, 30.0), (30.0, 60.0), (60.0, 90.0))"):
        "the realism table's own measurement ranges, named in its rows and reference values",
    ("evaluation/realism.py", 'out["lidar_far_60_90"]'): "a realism row's measurement range (its name says it)",
    ("evaluation/realism.py", 'out["ground_50_90"]'): "a realism row's measurement range (its name says it)",
    ("evaluation/realism.py", 'out["ground_30_50"]'): "a realism row's measurement range (its name says it)",
    ("evaluation/fidelity.py", '"| paper (average IoU) | divider | ped | boundary | mean |"'):
        "the paper's table header (its columns)",
    ("evaluation/realism.py", "for r_m in (30, 60, 90):"): "range rings of the realism LiDAR picture (radial)",
    ("service/drive_routes.py", "-180 <= box[0] and box[2] <= 180 and -90 <= box[1]"): "latitude in degrees",
    # owned by other helpers of issue 34: the integrator's edits (see the "tables" report)
}

_NAMES = set(T.CLASSES) | {c.replace("_", " ") for c in T.CLASSES} | {c.label.lower() for c in T.CLASS_TABLE}
_LINE_NAMES = set(T.LINE_CLASS_NAMES)
_EXTENT_TUPLES = {(0, 90), (-15, 15), (0, 90, -15, 15), (0, -15, 90, 15), (0, 30, 60, 90), (30, 60), (60, 90),
                  (30, 60, 90), (30, 90), (-90, 90), (180, 30)}
_EXTENT_FIELD = re.compile(r"^[xy]_?(min|max|range)$")


def _num(node) -> float | None:
    if isinstance(node, ast.Constant) and isinstance(node.value, (int, float)) and not isinstance(node.value, bool):
        return float(node.value)
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
        v = _num(node.operand)
        return None if v is None else -v
    return None


def _numbers(elts) -> tuple | None:
    vals = tuple(_num(e) for e in elts)
    return None if any(v is None for v in vals) else vals


def _docstrings(tree) -> set[int]:
    out = set()
    for n in ast.walk(tree):
        if isinstance(n, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and n.body:
            first = n.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                out.add(id(first.value))
    return out


def findings(path: str, text: str) -> list[tuple[int, str]]:
    """(line, what) of every spelled-out class table or extent in one module's code."""
    tree = ast.parse(text)
    docs = _docstrings(tree)
    out = []
    for n in ast.walk(tree):
        line = getattr(n, "lineno", 0)
        if isinstance(n, (ast.Tuple, ast.List, ast.Set)):
            # the names themselves, or heading rows of pairs such as a legend's (name, colour)
            heads = [e.elts[0] if isinstance(e, ast.Tuple) and e.elts else e for e in n.elts]
            names = [e.value for e in heads if isinstance(e, ast.Constant) and str(e.value).lower() in _NAMES]
            if len(names) >= 2:
                out.append((line, f"class names {names}"))
            vals = _numbers(n.elts)
            if vals is not None and vals in _EXTENT_TUPLES:
                out.append((line, f"extent numbers {vals}"))
        elif isinstance(n, ast.Constant) and isinstance(n.value, str) and id(n) not in docs:
            named = {c for c in _LINE_NAMES if re.search(rf"\b{c}\b", n.value)}
            if len(named) >= 2:
                out.append((line, f"a text naming the classes {sorted(named)}"))
        elif isinstance(n, ast.Call):
            vals = _numbers(n.args)
            if vals is not None and (vals in {(0, -15, 90, 15), (0, 90, -15, 15)} or vals[:2] == (0, 90)):
                out.append((line, f"the extent as arguments {vals}"))
            for k in n.keywords:
                first = n.args[0] if n.args else None
                if (k.arg == "nargs" and _num(k.value) == len(T.CLASSES) and isinstance(first, ast.Constant)
                        and "class" in str(first.value)):
                    out.append((line, "nargs = the class count"))
        elif isinstance(n, ast.Compare):
            if any(_num(c) in (90.0, 15.0, -15.0) for c in [n.left, *n.comparators]):
                out.append((line, "a comparison with the extent's 90 / 15"))
        elif isinstance(n, ast.BinOp) and isinstance(n.op, (ast.Div, ast.Mult)):
            if 90.0 in (_num(n.left), _num(n.right)):
                out.append((line, "90 in arithmetic"))
        elif isinstance(n, (ast.Assign, ast.AnnAssign)):
            targets = n.targets if isinstance(n, ast.Assign) else [n.target]
            value = n.value
            if _num(value) in (90.0, 15.0, -15.0) and any(isinstance(t, ast.Name) and _EXTENT_FIELD.match(t.id)
                                                           for t in targets):
                out.append((line, "an extent field set to 90 / 15"))
            for t in targets:
                if (isinstance(t, ast.Name) and t.id.strip("_").lower() in _NAMES and isinstance(value, ast.Constant)
                        and type(value.value) is int):
                    out.append((line, f"a class id written out for {t.id}"))
            if isinstance(value, ast.Tuple) and len(value.elts) == len(T.CLASSES) and _numbers(value.elts):
                for t in targets:
                    if isinstance(t, ast.Name) and "CLASS" in t.id.upper():
                        out.append((line, f"per-class values written out for {t.id}"))
    return sorted(set(out))


def _library_modules():
    for pkg in PACKAGES:
        for p in sorted((ROOT / pkg).rglob("*.py")):
            rel = p.relative_to(ROOT).as_posix()
            if rel not in SOURCES:
                yield rel, p.read_text()


def _allowed(rel: str, line_text: str) -> bool:
    return any(rel == path and piece in line_text for path, piece in ALLOWED)


def test_no_module_spells_the_class_table_or_the_extent_again():
    bad = []
    for rel, text in _library_modules():
        lines = text.splitlines()
        for line, what in findings(rel, text):
            src = lines[line - 1] if 0 < line <= len(lines) else ""
            if not _allowed(rel, src):
                bad.append(f"{rel}:{line}: {what}: {src.strip()}")
    assert not bad, "read runtime.types.CLASS_TABLE / runtime.grid.X_RANGE, Y_RANGE, INTERVALS_M instead:\n" + \
        "\n".join(bad)


def test_every_allowed_entry_is_still_needed():
    """An allow-list entry whose line is gone or no longer flagged (fixed, moved) must leave
    the list."""
    texts = dict(_library_modules())
    for path, piece in ALLOWED:
        assert path in texts, path
        lines = texts[path].splitlines()
        assert any(piece in lines[line - 1] for line, _ in findings(path, texts[path])), (path, piece)


@pytest.mark.parametrize("snippet, what", [
    ('X = ("divider", "ped_crossing")', "class names"),
    ('legend = [("divider", (0, 0, 255)), ("ped crossing", (255, 0, 0))]', "class names"),
    ('raise ValueError("0 divider or 1 boundary")', "a text naming the classes"),
    ("patch = (0.0, 90.0, -15.0, 15.0)", "extent numbers"),
    ("b = box(0.0, -15.0, 90.0, 15.0)", "the extent as arguments"),
    ("x = np.linspace(0.0, 90.0, 46)", "the extent as arguments"),
    ("class G:\n    xmax: float = 90.0", "an extent field"),
    ("x_range = (30.0, 90.0)", "extent numbers"),
    ("ok = (x >= 0) & (x < 90)", "a comparison"),
    ("W = int(90 / res)", "90 in arithmetic"),
    ("MY_CLASS_WEIGHTS = (1.0, 2.0, 4.0, 2.0)", "per-class values"),
    ("BOUNDARY = 3", "a class id written out"),
    ('p.add_argument("--class-weights", nargs=4)', "nargs"),
])
def test_the_scan_catches_each_kind_of_copy(snippet, what):
    assert any(what in w for _, w in findings("x.py", snippet)), findings("x.py", snippet)


def test_the_scan_leaves_docstrings_and_other_numbers_alone():
    text = ('"""Classes divider, ped_crossing and boundary on 0-90 m."""\n'
            "EGO = (90, 220, 90)\nquality = 90\ndef f(dmax=90.0):\n    return dmax\n")
    assert findings("x.py", text) == []


def test_the_single_sources_hold_together():
    assert T.CLASSES == tuple(c.name for c in T.CLASS_TABLE) and T.CLASSES[0] == "background"
    assert T.LINE_CLASSES == tuple(range(1, len(T.CLASSES)))
    assert set(T.CLASS_LABELS) == set(T.CLASS_COLOURS) == set(T.LINE_CLASSES)
    assert len(T.CLASS_LOSS_WEIGHTS) == len(T.CLASSES)
    assert G.PATCH == (*G.X_RANGE, *G.Y_RANGE)
    assert G.INTERVALS_M[0] == G.X_RANGE[0] and G.INTERVALS_M[-1] == G.X_RANGE[1]
    assert G.INTERVAL_PAIRS_M == tuple(zip(G.INTERVALS_M[:-1], G.INTERVALS_M[1:]))
    assert G.interval_edges((0.0, 120.0)) == (0.0, 30.0, 60.0, 90.0, 120.0)
    assert G.interval_edges((0.0, 100.0)) == (0.0, 30.0, 60.0, 90.0, 100.0)
    with pytest.raises(ValueError, match="x_range"):
        G.interval_edges((10.0, 0.0))


def test_the_readers_take_their_defaults_from_the_sources():
    from superfusion.datasets.map_expansion import DEFAULT_PATCH, PUBLIC_PATCH_M
    from superfusion.evaluation import fidelity, public_ap
    from superfusion.evaluation.iou import interval_names
    from superfusion.postprocess.formats import SUBMISSION_CLASSES
    from superfusion.runtime.config import ModelConfig

    g = G.BEVGrid()
    assert (g.xmin, g.xmax, g.ymin, g.ymax) == G.PATCH == DEFAULT_PATCH
    cfg = ModelConfig()
    assert cfg.x_range == G.X_RANGE and cfg.y_range == G.Y_RANGE
    # the authors' AP patch is derived: centred on the ego, twice the extent ahead
    assert public_ap.XBOUND == (-G.X_RANGE[1], G.X_RANGE[1]) and public_ap.YBOUND == G.Y_RANGE
    assert PUBLIC_PATCH_M == (public_ap.XBOUND[1] - public_ap.XBOUND[0], G.Y_RANGE[1] - G.Y_RANGE[0])
    assert public_ap.INTERVALS == tuple(interval_names()[:-1]) == ("0-30", "30-60", "60-90")
    assert SUBMISSION_CLASSES == T.LINE_CLASS_NAMES
    assert set(fidelity.CLASS_NAMES) <= set(T.CLASSES)


def test_the_rest_api_lists_the_table_s_classes():
    from superfusion.service.schemas import ElementOut

    schema = ElementOut.model_json_schema()
    assert schema["properties"]["type"]["enum"] == list(T.LINE_CLASS_NAMES)
    assert all(f"{c} {T.CLASSES[c]}" in schema["properties"]["cls"]["description"] for c in T.LINE_CLASSES)


def test_the_submission_reader_names_the_valid_types():
    from superfusion.postprocess.formats import from_submission
    from superfusion.runtime.errors import InputError

    bad = {"meta": {}, "results": {"t": [{"pts": [[0, 0], [1, 1]], "type": len(T.LINE_CLASSES)}]}}
    with pytest.raises(InputError) as e:
        from_submission(bad)
    assert "0 (divider), 1 (ped_crossing) or 2 (boundary)" in str(e.value)
