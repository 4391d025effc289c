"""The product never imports the lab: no module under python/ or nbf_ext/ imports bench/ or
experiments/ (by package name or by the name of one of their scripts, as `python X.py` puts a
script's folder on sys.path), nor puts either folder on sys.path; and nbf_ext imports nothing
of nbf (the renderer knows nothing about bodies).

The imports are read from the source (every `import` and `from` statement, at the top of a
module or inside a function), so a lazy import is caught as well as a module-level one."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAB = ("bench", "experiments")


def _lab_modules() -> set:
    """The names a lab script or helper is imported by: its file stem (bench/_meta.py: `_meta`)."""
    names = set(LAB)
    for folder in LAB:
        names |= {p.stem for p in (ROOT / folder).glob("*.py")}
    return names


def _product_files() -> list:
    return sorted((ROOT / "python").rglob("*.py")) + sorted((ROOT / "nbf_ext").rglob("*.py"))


def _imports(path: Path) -> list:
    """(line, top-level module name) of every absolute import in the file."""
    tree = ast.parse(path.read_text(), filename=str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name.split(".")[0]) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.lineno, node.module.split(".")[0]))
    return found


def _lab_path_strings(path: Path) -> list:
    """(line, text) of string constants that name a lab folder as a path (e.g. in sys.path
    edits or spec_from_file_location calls)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    hits = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) \
                and node.func.attr in ("insert", "append") and "path" in ast.unparse(node.func.value):
            text = ast.unparse(node)
            if any(name in text for name in LAB):
                hits.append((node.lineno, text))
    return hits


def test_the_lab_has_scripts_to_guard_against():
    # the walk below is only a test if there are lab names to look for and files to look in
    names = _lab_modules()
    assert {"_meta", "bench_render", "fit_sweep"} <= names
    assert len(_product_files()) > 50


@pytest.mark.parametrize("path", _product_files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_product_module_imports_no_lab_module(path):
    lab = _lab_modules()
    bad = [(line, name) for line, name in _imports(path) if name in lab]
    assert not bad, f"{path.relative_to(ROOT)} imports the lab: {bad}"
    assert not _lab_path_strings(path), f"{path.relative_to(ROOT)} puts a lab folder on sys.path"


@pytest.mark.parametrize("path", sorted((ROOT / "nbf_ext").rglob("*.py")), ids=lambda p: p.name)
def test_nbf_ext_imports_nothing_of_nbf(path):
    bad = [(line, name) for line, name in _imports(path) if name == "nbf"]
    assert not bad, f"nbf_ext/{path.name} imports nbf: {bad}"


def test_the_walk_sees_lazy_imports(tmp_path):
    # a probe file with a lab import inside a function and a sys.path edit: both must be found
    probe = tmp_path / "probe.py"
    probe.write_text("import sys\n\ndef f():\n    import _meta\n    from bench_fit import scene\n"
                     "    sys.path.insert(0, 'experiments')\n")
    names = {name for _, name in _imports(probe)}
    assert {"_meta", "bench_fit"} <= names & _lab_modules()
    assert len(_lab_path_strings(probe)) == 1
