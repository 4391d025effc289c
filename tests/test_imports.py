"""The product never imports the lab: no module under python/ or nbf_ext/ imports bench/ or
experiments/ (by package name or by the name of one of their scripts, as `python X.py` puts a
script's folder on sys.path), nor puts either folder on sys.path; and nbf_ext imports nothing
of nbf (the renderer knows nothing about bodies).

The package is in layers: the core (body, nbv, model, fit, data, camera, detect, metrics, ...)
imports no application; an application (inference, train, eval) imports the core only, never
another application; the commands (cli) sit on top and are the only modules that read
argparse, besides a few module entry points.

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


# ---------------------------------------------------------------------------- layers

PACKAGE = ROOT / "python"
#: The applications, by the modules (or packages) that make each; every other nbf module is
#: core, except the commands, which may import every application.
APPLICATIONS = {
    # the package and the documented names that alias its modules
    "inference": ("nbf.inference", "nbf.infer", "nbf.infer_people", "nbf.demo",
                  "nbf.panels"),
    "train": ("nbf.train",),
    "eval": ("nbf.eval",),
}
COMMANDS = ("nbf.cli", "nbf.__main__")
#: modules run as scripts (``python -m nbf.body.build_template``) that parse their own
#: arguments; every other reader of argparse is a command
ENTRY_POINTS = {"nbf.baseline", "nbf.body.build_population", "nbf.body.build_template",
                "nbf.data.demo_samples", "nbf.nbv.export"}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _known_modules() -> set:
    return {_module_name(p) for p in PACKAGE.rglob("*.py")}


def _nbf_imports(path: Path, modules: set) -> list:
    """(line, module) of every nbf module the file imports, relative imports resolved and
    `from nbf import detect` read as the module nbf.detect."""
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names if a.name.split(".")[0] == "nbf"]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[:len(package.split(".")) - node.level + 1]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module or ""
            if source.split(".")[0] != "nbf":
                continue
            for alias in node.names:
                sub = f"{source}.{alias.name}"
                found.append((node.lineno, sub if sub in modules else source))
    return found


def _layer(module: str) -> str:
    """"commands", an application's name, or "core"."""
    if any(module == c or module.startswith(c + ".") for c in COMMANDS):
        return "commands"
    for app, roots in APPLICATIONS.items():
        if any(module == r or module.startswith(r + ".") for r in roots):
            return app
    return "core"


def _layer_violations(path: Path, modules: set) -> list:
    here = _layer(_module_name(path))
    bad = []
    for line, target in _nbf_imports(path, modules):
        there = _layer(target)
        if there == "commands" and here != "commands":
            bad.append((line, target, "imports the commands"))
        elif here == "core" and there != "core":
            bad.append((line, target, f"core imports the {there} application"))
        elif here not in ("core", "commands") and there not in ("core", here, "commands"):
            bad.append((line, target, f"the {here} application imports the {there} application"))
    return bad


def test_every_application_is_there():
    # the walk is only a test if each named application exists and the rest is core
    modules = _known_modules()
    for roots in APPLICATIONS.values():
        for r in roots:
            assert r in modules, r
    assert {"nbf.metrics", "nbf.baseline", "nbf.loading", "nbf.fit.pipeline"} <= modules
    assert _layer("nbf.eval.runner") == "eval" and _layer("nbf.fit.fitter") == "core"


@pytest.mark.parametrize("path", sorted(PACKAGE.rglob("*.py")),
                         ids=lambda p: str(p.relative_to(PACKAGE)))
def test_no_application_imports_another(path):
    bad = _layer_violations(path, _known_modules())
    assert not bad, f"{path.relative_to(ROOT)}: {bad}"


def test_the_layer_walk_finds_a_crossing(tmp_path):
    # probe files inside a copy of the layout: eval importing infer (relative and absolute,
    # lazily), and a core module importing eval, must all be found
    pkg = tmp_path / "nbf"
    (pkg / "eval").mkdir(parents=True)
    (pkg / "fit").mkdir()
    (pkg / "inference").mkdir()
    for f in ("__init__.py", "inference/__init__.py", "eval/__init__.py", "fit/__init__.py"):
        (pkg / f).write_text("")
    (pkg / "eval" / "command.py").write_text(
        "def f():\n    from ..inference import load_gmm\n    import nbf.inference\n"
        "    from nbf import inference\n    from . import runner\n")
    (pkg / "fit" / "probe.py").write_text("from nbf.eval import command\n")
    global PACKAGE
    saved, PACKAGE = PACKAGE, tmp_path
    try:
        modules = _known_modules()
        crossing = _layer_violations(pkg / "eval" / "command.py", modules)
        upward = _layer_violations(pkg / "fit" / "probe.py", modules)
    finally:
        PACKAGE = saved
    assert [t for _, t, _ in crossing] == ["nbf.inference"] * 3
    assert [t for _, t, _ in upward] == ["nbf.eval.command"]


def test_only_the_commands_and_entry_points_read_argparse():
    readers = {_module_name(p) for p in PACKAGE.rglob("*.py")
               if "argparse" in {name for _, name in _imports(p)}}
    assert {"nbf.cli", "nbf.cli.fit", "nbf.cli.eval"} <= readers  # the walk sees them
    assert {m for m in readers if _layer(m) != "commands"} == ENTRY_POINTS


def test_the_documented_inference_names_are_its_modules():
    # nbf.infer & co. (docs/inference.md, the README) alias the package's modules: the same
    # objects, so private names and monkeypatching reach the code that runs
    import nbf.demo
    import nbf.infer
    import nbf.infer_people
    import nbf.panels
    from nbf.inference import demo, images, panels, people
    assert nbf.infer is images and nbf.infer_people is people
    assert nbf.demo is demo and nbf.panels is panels
    from nbf.infer import fit_paths
    assert fit_paths is images.fit_paths
