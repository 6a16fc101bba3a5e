"""The optional parts of the install (``pip install 'geowizard-recon[EXTRA]'``) and the check that names them.

The base install meshes given cues and the built-in example; each extra adds
the packages of one kind of work. A feature whose packages are missing stops
at once, before any work, with one line that says which extra installs them
(``--preview needs pyvista: pip install 'geowizard-recon[preview]'``), instead
of an ImportError deep in a run.
"""

from __future__ import annotations

import importlib.util

from recon.errors import InputError

#: The modules each extra provides, as they are imported (pyproject.toml's extras install them).
EXTRAS: dict[str, tuple[str, ...]] = {
    "predict": ("torch", "diffusers", "transformers", "accelerate", "safetensors", "huggingface_hub"),
    "preview": ("pyvista",),
    "open3d": ("open3d",),
    "exr": ("OpenEXR",),
    "eval": ("h5py",),
    "ray": ("ray",),
    "app": ("gradio",),
    "train": ("yaml", "tensorboard", "peft", "h5py", "OpenEXR", "skimage"),
}

#: pip's names where they differ from the module's.
_PACKAGE_NAMES = {"OpenEXR": "openexr", "yaml": "pyyaml", "skimage": "scikit-image"}


class MissingExtraError(InputError, ImportError):
    """A feature was asked for whose optional packages are not installed; the message names the extra.

    The tools report it in one line and exit with status 2; library callers
    can catch it as an ``ImportError``.
    """


def missing_extra(extra: str, feature: str) -> str | None:
    """None when ``extra``'s packages can be imported, else the message saying how to install them.

    Only looks the packages up (``importlib.util.find_spec``): nothing is imported.
    """
    missing = [_PACKAGE_NAMES.get(name, name) for name in EXTRAS[extra] if importlib.util.find_spec(name) is None]
    if not missing:
        return None
    return f"{feature} needs {', '.join(missing)}: pip install 'geowizard-recon[{extra}]'"


def require(extra: str, feature: str) -> None:
    """Raise :class:`MissingExtraError` unless ``extra``'s packages can be imported."""
    message = missing_extra(extra, feature)
    if message is not None:
        raise MissingExtraError(message)
