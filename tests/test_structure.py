"""Dependencies run one way: the numerical core imports no edge module, recon reaches geowizard only at its edges.

Read from the source (every import, also those inside functions), so a lazy
import cannot hide a dependency. Imports under ``if TYPE_CHECKING:`` and the
compatibility shims in a module-level ``__getattr__`` are not dependencies.
"""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CORE = [
    "camera",
    "conventions",
    "checks",
    "config",
    "errors",
    "normals",
    "scale_shift",
    "_scale_shift_kernels",
    "bini",
    "_bini_kernels",
    "_bini_torch",
    "fusion",
    "plausibility",
    "metrics",
    "synthetic",
]
EDGE = [
    "recon.io",
    "recon.outputs",
    "recon.export",
    "recon.cli",
    "recon.cli_common",
    "recon.cues",
    "recon.predictor",
    "recon.reconstruction",
    "recon.reconstruct",
    "recon.preview",
    "geowizard",
]
# The modules of recon that may load the predictor (the command-line tools and the library's edge).
RECON_TO_GEOWIZARD = {
    "recon.cli",
    "recon.cues.cli",
    "recon.predictor",
    "recon.evaluation.cli",
    # recon-app is an edge like the command lines: its page lists the domains, its pictures use GeoWizard's colours.
    "recon.app.cli",
    "recon.app.page",
    "recon.app.job",
}
# What of recon the predictor package may use: conventions, readers, errors, the CLI helpers and the batch runner.
GEOWIZARD_TO_RECON = {
    "recon",
    "recon.conventions",
    "recon.io",
    "recon.errors",
    "recon.outputs",
    "recon.cli_common",
    "recon.checks",
    "recon.config",
    "recon.batch",
    # Training derives missing normals with the toolkit's fitter, at the datasets' cameras (issue 17).
    "recon.camera",
    "recon.normals",
    # Validation during training scores with the toolkit's metrics (spec R7), which import only the above.
    "recon.metrics",
    # The one bounded reader of JSON and YAML (run files, manifests, trainer states, model_index.json), and the
    # plausibility rule for depth and cameras that training shares with recon-cues and recon-eval (issue 34).
    "recon.structured",
    "recon.plausibility",
}


def imported_modules(path: Path) -> set[str]:
    """Every module ``path`` imports, wherever in the file, except TYPE_CHECKING blocks and ``__getattr__``."""
    tree = ast.parse(path.read_text())
    skipped = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            skipped |= {id(n) for n in ast.walk(node)}
        if isinstance(node, ast.FunctionDef) and node.name == "__getattr__":
            skipped |= {id(n) for n in ast.walk(node)}
    modules = set()
    package = ".".join(path.relative_to(ROOT).with_suffix("").parts[:-1])
    for node in ast.walk(tree):
        if id(node) in skipped:
            continue
        if isinstance(node, ast.Import):
            modules |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(
                    package.split(".")[: len(package.split(".")) - node.level + 1] + ([base] if base else [])
                )
            modules.add(base)
            modules |= {f"{base}.{alias.name}" for alias in node.names if is_module(f"{base}.{alias.name}")}
    return modules


def is_module(name: str) -> bool:
    """Whether ``name`` is one of the project's modules or packages (not a name inside one)."""
    path = ROOT.joinpath(*name.split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def module_name(path: Path) -> str:
    name = ".".join(path.relative_to(ROOT).with_suffix("").parts)
    return name.removesuffix(".__init__")


def under(module: str, prefixes) -> bool:
    return any(module == p or module.startswith(p + ".") for p in prefixes)


@pytest.mark.parametrize("name", CORE)
def test_the_numerical_core_imports_no_edge_module(name):
    offending = {m for m in imported_modules(ROOT / "recon" / f"{name}.py") if under(m, EDGE)}
    assert not offending, f"recon.{name} imports {sorted(offending)}"


def test_recon_reaches_geowizard_only_at_its_edges():
    for path in (ROOT / "recon").rglob("*.py"):
        if module_name(path) in RECON_TO_GEOWIZARD:
            continue
        offending = {m for m in imported_modules(path) if under(m, ["geowizard"])}
        assert not offending, f"{module_name(path)} imports {sorted(offending)}"


def test_geowizard_never_imports_the_reconstruction_chain():
    for path in (ROOT / "geowizard").rglob("*.py"):
        recon_modules = {m for m in imported_modules(path) if under(m, ["recon"])}
        offending = {
            m
            for m in recon_modules
            if not any(m == allowed or m.startswith(allowed + ".") for allowed in GEOWIZARD_TO_RECON - {"recon"})
            and m != "recon"
        }
        assert not offending, f"{module_name(path)} imports {sorted(offending)}"


@pytest.mark.parametrize(
    "code, absent",
    [
        ("import recon.camera", ["torch", "numba", "scipy"]),
        ("import recon; recon.Intrinsics", ["torch", "numba"]),
        ("from recon.cli import build_parser; build_parser().format_help()", ["torch", "numba", "numpy", "diffusers"]),
        ("from recon.cues.cli import build_parser; build_parser().format_help()", ["torch", "numba", "diffusers"]),
        ("from geowizard.cli import build_parser; build_parser().format_help()", ["torch", "numba", "diffusers"]),
        ("from recon.evaluation.cli import build_parser; build_parser().format_help()", ["torch", "numba", "scipy"]),
    ],
)
def test_light_imports_stay_light(code, absent):
    probe = f"{code}; import sys; print(' '.join(m for m in {absent!r} if m in sys.modules))"
    loaded = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True, cwd=ROOT)
    assert loaded.stdout.strip() == ""


def test_the_top_level_api():
    import recon

    # In a fresh interpreter the name is the function (this one may have imported the old module path already).
    fresh = "import recon; print(recon.reconstruct.__module__, recon.reconstruct.__name__)"
    found = subprocess.run([sys.executable, "-c", fresh], capture_output=True, text=True, check=True, cwd=ROOT)
    assert found.stdout.split() == ["recon.reconstruction", "reconstruct"]
    for name in (
        "Reconstruction",
        "ReconstructionConfig",
        "integrate",
        "fit_depth_geometry",
        "depth_to_mesh",
        "export_mesh",
        "read_depth",
        "write_depth",
        "read_normals",
        "write_normals",
        "read_image",
        "fuse",
    ):
        assert name in recon.__all__ and getattr(recon, name) is not None
    for name in recon.__all__:  # every exported name resolves, to the object of its defining module
        value = getattr(recon, name)
        assert name == "__version__" or getattr(value, "__module__", "recon").startswith("recon"), name
    import recon.reconstruct  # the old module path: still there, and still callable as the function

    assert callable(recon.reconstruct)
    from recon.reconstruct import ReconstructionConfig, reconstruct  # noqa: F401


def test_the_evaluation_readers_and_metrics_import_neither_diffusers_nor_geowizard():
    for path in (ROOT / "recon" / "evaluation").rglob("*.py"):
        if module_name(path) == "recon.evaluation.cli":
            continue
        offending = {m for m in imported_modules(path) if under(m, ["geowizard", "diffusers", "transformers"])}
        assert not offending, f"{module_name(path)} imports {sorted(offending)}"
