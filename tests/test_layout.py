"""The method-first layout holds: each package imports only the packages below it, pyproject installs every
package, and runs trained before the re-layout (old class paths in their ``config.yml``) still load."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest
import tomllib
import yaml

REPO = Path(__file__).resolve().parents[1]

ALLOWED: dict[str, set[str]] = {
    "common": set(),
    "scenes": {"common"},
    "kplanes": {"common"},
    "protocol": {"common", "scenes"},
    "nerfbusters": {"common", "scenes", "protocol", "kplanes"},
    "disentangle": {"common", "scenes", "kplanes"},
    "triplane": {"common", "scenes"},
    "laplace": {"common"},
    "method_configs": {"common", "scenes", "kplanes", "protocol", "nerfbusters", "disentangle", "triplane", "laplace"},
    "scripts": {"common", "scenes", "kplanes", "protocol", "nerfbusters", "disentangle", "triplane", "laplace"},
}
"""What each package may import (besides itself). A method imports another method only where it builds on it, and its
package docstring says so (nerfbusters on the protocol's visibility; disentangle on the K-Planes model)."""


def _package_files() -> dict[str, list[Path]]:
    out: dict[str, list[Path]] = {"method_configs": sorted((REPO / "method_configs").glob("*.py"))}
    for pkg in ALLOWED:
        if pkg != "method_configs":
            out[pkg] = sorted((REPO / "prob3d_plugins" / pkg).glob("*.py"))
    return out


def _imported_packages(path: Path) -> set[str]:
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        names = []
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        for name in names:
            parts = name.split(".")
            if parts[0] == "prob3d_plugins" and len(parts) > 1 and parts[1] in ALLOWED:
                found.add(parts[1])
            if parts[0] == "benchmarks":
                found.add("benchmarks")
    return found


def test_every_package_imports_only_what_it_builds_on() -> None:
    bad = []
    for pkg, files in _package_files().items():
        assert files, f"package {pkg} has no modules"
        for path in files:
            for dep in _imported_packages(path) - ALLOWED[pkg] - {pkg}:
                bad.append(f"{path.relative_to(REPO)} imports {dep}")
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize(
    "pkg, dep", [("nerfbusters", "protocol"), ("nerfbusters", "kplanes"), ("disentangle", "kplanes")]
)
def test_a_method_that_builds_on_another_says_so(pkg: str, dep: str) -> None:
    doc = ast.get_docstring(ast.parse((REPO / "prob3d_plugins" / pkg / "__init__.py").read_text())) or ""
    assert "Builds on" in doc and f"prob3d_plugins.{dep}" in doc


def test_pyproject_installs_every_package() -> None:
    config = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    on_disk = {"prob3d_plugins"} | {
        f"prob3d_plugins.{p.parent.name}" for p in (REPO / "prob3d_plugins").glob("*/__init__.py")
    }
    assert set(config["packages"]) == on_disk | {"prob3d_plugins.method_configs"}
    assert config["package-dir"] == {"prob3d_plugins.method_configs": "method_configs"}
    assert not (REPO / "prob3d_plugins" / "method_configs").exists()


OLD_CONFIG = """
!!python/object:nerfstudio.pipelines.base_pipeline.VanillaPipelineConfig
_target: !!python/name:nerfstudio.pipelines.base_pipeline.VanillaPipeline ''
model: !!python/object:prob3d_plugins.models.kplanes.KPlanesModelConfig
  _target: !!python/name:prob3d_plugins.models.kplanes.KPlanesModel ''
  decoder: explicit
"""


def test_a_config_written_before_the_relayout_still_loads() -> None:
    import prob3d_plugins  # noqa: F401  (installs the aliases of the old module paths)
    from prob3d_plugins.kplanes.model import KPlanesModel, KPlanesModelConfig

    config = yaml.load(OLD_CONFIG, Loader=yaml.Loader)
    assert type(config.model) is KPlanesModelConfig and config.model._target is KPlanesModel
    assert config.model.decoder == "explicit"
    from prob3d_plugins.evaluation.protocol_metrics import masked_psnr  # an old path of a moved function

    from prob3d_plugins.common.image_metrics import masked_psnr as new_masked_psnr

    assert masked_psnr is new_masked_psnr


def test_old_paths_are_only_aliases() -> None:
    from prob3d_plugins.common.moved_modules import MOVED

    for old, new in MOVED.items():
        assert old not in sys.modules or sys.modules[old].__doc__.startswith("Moved to"), old
        assert (
            REPO / (new.replace("prob3d_plugins.method_configs", "method_configs").replace(".", "/") + ".py")
        ).exists() or (REPO / new.replace(".", "/") / "__init__.py").exists(), new
    with pytest.raises(ModuleNotFoundError):
        __import__("prob3d_plugins.models.no_such_module")


def _benchmark_loads(source: str) -> list[str]:
    """The calls in ``source`` that load a ``benchmarks/`` file as a module (``spec_from_file_location``,
    ``SourceFileLoader``, ``runpy.run_path`` in a function, or at module level, that names ``benchmarks``) and its
    imports of a ``benchmarks`` package."""
    tree = ast.parse(source)
    found: dict[int, str] = {}
    for scope in [tree, *(n for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)))]:
        names_benchmarks = "benchmarks" in (source if scope is tree else ast.get_source_segment(source, scope) or "")
        for node in ast.walk(scope):
            if isinstance(node, ast.Call) and names_benchmarks:
                name = node.func.attr if isinstance(node.func, ast.Attribute) else getattr(node.func, "id", "")
                if name in {"spec_from_file_location", "SourceFileLoader", "run_path"}:
                    found[node.lineno] = (ast.get_source_segment(source, node) or name).splitlines()[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import) and any(a.name.split(".")[0] == "benchmarks" for a in node.names):
            found[node.lineno] = ast.get_source_segment(source, node) or "import benchmarks"
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").split(".")[0] == "benchmarks":
            found[node.lineno] = ast.get_source_segment(source, node) or "from benchmarks"
    return [found[k] for k in sorted(found)]


def test_tests_and_library_never_import_a_benchmark_script() -> None:
    """Tests import the library (a benchmark may be run as a program, never loaded by path), and no library module
    imports ``benchmarks``."""
    bad = '_s = importlib.util.spec_from_file_location("b", REPO / "benchmarks" / "x.py")\nfrom benchmarks import x\n'
    assert len(_benchmark_loads(bad)) == 2  # the check sees both
    assert not _benchmark_loads('subprocess.run([sys.executable, "benchmarks/x.py", "figure"])\n')
    found = [
        f"{p.relative_to(REPO)}: {c}"
        for p in sorted((REPO / "tests").glob("*.py"))
        for c in _benchmark_loads(p.read_text())
    ]
    library = sorted((REPO / "prob3d_plugins").rglob("*.py")) + sorted((REPO / "method_configs").rglob("*.py"))
    found += [f"{p.relative_to(REPO)} imports benchmarks" for p in library if "benchmarks" in _imported_packages(p)]
    assert not found, "\n".join(found)


def test_benchmarks_import_the_library_never_the_cli_scripts() -> None:
    """A benchmark calls library functions (``generate``, ``load_rows``, ``posterior_to_folder``, ...), never a
    console script's ``main`` or anything else in ``prob3d_plugins.scripts``."""
    assert "scripts" in _imported_packages_of("from prob3d_plugins.scripts.make_scene import main\n")  # it can fail
    found = [
        f"{p.relative_to(REPO)} imports prob3d_plugins.scripts"
        for p in sorted((REPO / "benchmarks").glob("*.py"))
        if "scripts" in _imported_packages(p)
    ]
    assert not found, "\n".join(found)


def _imported_packages_of(source: str) -> set[str]:
    """:func:`_imported_packages` of a source string."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "x.py"
        path.write_text(source)
        return _imported_packages(path)


def _old_path_mentions(text: str) -> list[str]:
    """The old (pre-re-layout) module names in ``text``, dotted (``prob3d_plugins.models.kplanes``) or as paths
    (``prob3d_plugins/models/kplanes.py``)."""
    import re

    from prob3d_plugins.common.moved_modules import MOVED, OLD_PACKAGES

    old = sorted(set(MOVED) | set(OLD_PACKAGES), key=len, reverse=True)
    dotted = re.compile(r"\b(" + "|".join(re.escape(n) for n in old) + r")\b(?![/\w])")
    slashed = re.compile(r"\b(" + "|".join(re.escape(n.replace(".", "/")) for n in old) + r")(\.py\b|/)")
    return [m.group(0) for m in dotted.finditer(text)] + [m.group(0) for m in slashed.finditer(text)]


def test_nothing_refers_to_an_old_module_path() -> None:
    """Code, docstrings, docs and benchmarks name the new homes; only the alias table, this file, the changelog and
    docs/compat.md (which explains the aliases) may name the old paths."""
    assert _old_path_mentions("see prob3d_plugins.models.kplanes and prob3d_plugins/evaluation/protocol.py") == [
        "prob3d_plugins.models.kplanes",
        "prob3d_plugins/evaluation/protocol.py",
    ]
    assert not _old_path_mentions("prob3d_plugins.kplanes.model and prob3d_plugins/protocol/metrics.py")
    allowed = {"prob3d_plugins/common/moved_modules.py", "tests/test_layout.py", "CHANGELOG.md", "docs/compat.md"}
    files = [REPO / "README.md", *sorted((REPO / "docs").rglob("*.md")), *sorted((REPO / "benchmarks").glob("*.*"))]
    for folder in ("prob3d_plugins", "method_configs", "tests"):
        files += sorted(p for p in (REPO / folder).rglob("*.py"))
    found = []
    for path in files:
        rel = path.relative_to(REPO).as_posix()
        if rel not in allowed and path.suffix in {".py", ".md", ".sh"}:
            found += [f"{rel}: {m}" for m in _old_path_mentions(path.read_text())]
    assert not found, "\n".join(found)


def _not_thin(source: str) -> list[str]:
    """What makes a CLI module more than tyro parsing plus a call into the library: a top-level function other than
    ``main``/``main_*``/``parse``/``run``, a class that is not a ``@dataclass`` of options, or more than 120 lines."""
    tree = ast.parse(source)
    found = []
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            name = node.name.lstrip("_")
            if not (name in {"main", "parse", "run"} or name.startswith("main_")):
                found.append(f"function {node.name}")
        elif isinstance(node, ast.ClassDef):
            decorators = {getattr(d, "id", getattr(d, "attr", "")) for d in node.decorator_list}
            if "dataclass" not in decorators:
                found.append(f"class {node.name}")
    if len(source.splitlines()) > 120:
        found.append(f"{len(source.splitlines())} lines")
    return found


def test_console_scripts_are_thin() -> None:
    """``prob3d_plugins/scripts/*.py`` parse options with tyro and call the library: the work lives in the method
    packages, where tests and benchmarks import it."""
    assert _not_thin("def render_frames(x):\n    pass\n") == ["function render_frames"]  # the check can fail
    assert not _not_thin("@dataclass\nclass Args:\n    x: int = 0\n\ndef main(argv=None):\n    return 0\n")
    found = [
        f"{p.name}: {what}"
        for p in sorted((REPO / "prob3d_plugins" / "scripts").glob("*.py"))
        if p.name not in {"__init__.py", "cli.py"}
        for what in _not_thin(p.read_text())
    ]
    assert not found, "\n".join(found)
