"""The examples in the public docstrings run and print what they show."""

import doctest
import importlib
import pkgutil

import pytest

import geowizard
import recon


def _modules(package) -> list[str]:
    names = [info.name for info in pkgutil.walk_packages(package.__path__, package.__name__ + ".")]
    return [name for name in names if not name.endswith("__main__")]  # a __main__ module runs a tool


MODULES = _modules(recon) + _modules(geowizard)


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.NORMALIZE_WHITESPACE, verbose=False)
    assert result.failed == 0, f"{result.failed} of {result.attempted} examples in {name} failed (see the output)"


def test_the_public_stages_have_examples():
    """A newcomer can copy a working call from each of these docstrings."""
    documented = {
        "recon.core.camera": ["Intrinsics.from_fov", "Intrinsics.resize", "Intrinsics.to_half_pixel"],
        "recon.core.conventions": ["convert_normals"],
        "recon.core.normals": ["normals_from_depth", "angular_error_deg"],
        "recon.core.checks": ["check_shape"],
    }
    finder = doctest.DocTestFinder()
    for module_name, qualnames in documented.items():
        found = {t.name.split(".", 2)[-1]: t for t in finder.find(importlib.import_module(module_name))}
        for qualname in qualnames:
            assert found.get(qualname) and found[qualname].examples, f"{module_name}.{qualname} has no example"
