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

#: The layers of recon, bottom up, and what each may import from the project. ``recon.errors``, ``recon.extras``,
#: ``recon.argtypes`` and ``recon._lazy`` are the base every layer uses.
BASE = ["recon.errors", "recon.extras", "recon.argtypes", "recon._lazy"]
LAYERS = {
    "recon.core": ["recon.core", *BASE],
    "recon.io": ["recon.io", "recon.core", *BASE],
    "recon.pipeline": ["recon.pipeline", "recon.io", "recon.core", *BASE],
    # one photo's files read and checked for the main job: what recon-mesh and recon-app both call
    "recon.inputs": ["recon.inputs", "recon.pipeline", "recon.io", "recon.core", *BASE],
    # the subsystems: many frames, many samples, many items; each may use the ones listed before it
    "recon.batch": ["recon.batch", "recon.io", "recon.core", *BASE],
    "recon.cues": ["recon.cues", "recon.batch", "recon.pipeline", "recon.io", "recon.core", *BASE],
    "recon.evaluation": ["recon.evaluation", "recon.batch", "recon.pipeline", "recon.io", "recon.core", *BASE],
    # scenes with known answers: miniature benchmarks open with the benchmarks' own readers
    "recon.testing": [
        "recon.testing",
        "recon.evaluation",
        "recon.inputs",
        "recon.pipeline",
        "recon.io",
        "recon.core",
        *BASE,
    ],
}
#: The faces: command lines and the app. Nothing below them imports one.
FACES = ["recon.cli", "recon.app", "recon.cues.cli", "recon.evaluation.cli", "geowizard.cli", "geowizard.training.cli"]
#: The modules of recon that may load the predictor: the faces and the main job's one hand-off (``as_predictor``).
RECON_TO_GEOWIZARD = {"recon.pipeline", "recon.cli", "recon.app", "recon.cues.cli", "recon.evaluation.cli"}
#: What of recon the predictor package may use: the core, the readers and writers, the base, the public top level, and
#: the batch runner its folder mode runs on. Its command lines also take the tools' shared helpers.
GEOWIZARD_TO_RECON = ["recon.core", "recon.io", "recon.batch", *BASE]
GEOWIZARD_FACES_TO_RECON = [*GEOWIZARD_TO_RECON, "recon.cli.common"]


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


def project_modules(folder: str):
    """(module name, path) of every module under ``folder`` of the project."""
    for path in sorted((ROOT / folder).rglob("*.py")):
        yield module_name(path), path


def project_imports(path: Path) -> set[str]:
    return {m for m in imported_modules(path) if under(m, ["recon", "geowizard"])}


def test_every_import_of_the_project_names_a_module_or_a_name_it_defines():
    """A lazy import of a moved module fails only when its line runs; read from the source, it fails here."""
    import importlib

    for folder in ("recon", "geowizard", "tests", "benchmarks"):
        for name, path in project_modules(folder):
            tree = ast.parse(path.read_text())
            for node in ast.walk(tree):
                if (
                    isinstance(node, ast.ImportFrom)
                    and not node.level
                    and under(node.module or "", ["recon", "geowizard"])
                ):
                    module = importlib.import_module(node.module)
                    missing = [
                        a.name
                        for a in node.names
                        if not hasattr(module, a.name) and not is_module(f"{node.module}.{a.name}")
                    ]
                    assert not missing, f"{name}:{node.lineno} imports {missing} from {node.module}, which has none"
                elif isinstance(node, ast.Import):
                    for alias in node.names:
                        if under(alias.name, ["recon", "geowizard"]):
                            assert is_module(alias.name), (
                                f"{name}:{node.lineno} imports {alias.name}, which does not exist"
                            )


@pytest.mark.parametrize("layer", sorted(LAYERS))
def test_each_layer_imports_only_the_layers_below_it(layer):
    for name, path in project_modules("recon"):
        if under(name, [layer]) and not under(name, FACES):
            offending = {m for m in project_imports(path) if m != "recon" and not under(m, LAYERS[layer])}
            if name == "recon.pipeline":  # the one hand-off to the predictor: its settings and its checkpoint
                offending -= {m for m in offending if under(m, ["geowizard.config", "geowizard.loading"])}
            assert not offending, f"{name} imports {sorted(offending)}"


def test_nothing_below_the_faces_imports_one():
    for folder in ("recon", "geowizard"):
        for name, path in project_modules(folder):
            if under(name, FACES) or name.endswith("__main__"):
                continue
            offending = {m for m in project_imports(path) if under(m, FACES)}
            assert not offending, f"{name} imports {sorted(offending)}"


def test_the_app_calls_the_library_not_another_face():
    """The page builds the library's arguments itself; of the command lines it uses only the shared helpers."""
    for name, path in project_modules("recon/app"):
        offending = {
            m for m in project_imports(path) if under(m, FACES) and not under(m, ["recon.app", "recon.cli.common"])
        }
        assert not offending, f"{name} imports {sorted(offending)}"


def test_recon_reaches_geowizard_only_at_its_edges():
    for name, path in project_modules("recon"):
        if under(name, RECON_TO_GEOWIZARD):
            continue
        offending = {m for m in imported_modules(path) if under(m, ["geowizard"])}
        assert not offending, f"{name} imports {sorted(offending)}"


def test_geowizard_uses_only_the_core_the_readers_and_the_top_level_of_recon():
    for name, path in project_modules("geowizard"):
        allowed = GEOWIZARD_FACES_TO_RECON if under(name, FACES) else GEOWIZARD_TO_RECON
        offending = {m for m in project_imports(path) if under(m, ["recon"]) and m != "recon" and not under(m, allowed)}
        assert not offending, f"{name} imports {sorted(offending)}"


#: Module names that mean the same in every package: its command line and its configuration.
SHARED_MEANINGS = {"cli", "config"}


def test_no_two_modules_share_a_name_unless_they_mean_the_same():
    for folder in ("recon", "geowizard"):
        found = {}
        for name, path in project_modules(folder):
            if path.name != "__init__.py" and path.stem not in SHARED_MEANINGS:
                found.setdefault(path.stem, []).append(name)
        twins = {stem: names for stem, names in found.items() if len(names) > 1}
        assert not twins, twins


@pytest.mark.parametrize(
    "code, absent",
    [
        ("import recon.core.camera", ["torch", "numba", "scipy"]),
        ("import recon; recon.Intrinsics", ["torch", "numba"]),
        (
            "from recon.cli.recon_mesh import build_parser; build_parser().format_help()",
            ["torch", "numba", "numpy", "diffusers"],
        ),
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
    assert found.stdout.split() == ["recon.pipeline", "reconstruct"]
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


def test_the_evaluation_readers_and_metrics_import_neither_diffusers_nor_geowizard():
    for path in (ROOT / "recon" / "evaluation").rglob("*.py"):
        if module_name(path) == "recon.evaluation.cli":
            continue
        offending = {m for m in imported_modules(path) if under(m, ["geowizard", "diffusers", "transformers"])}
        assert not offending, f"{module_name(path)} imports {sorted(offending)}"
