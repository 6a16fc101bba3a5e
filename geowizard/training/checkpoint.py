"""The weights inside a checkpoint folder (spec R6): written, restored, and chosen for export.

A full run keeps diffusers folders, ``unet/`` and ``unet_ema/``. A LoRA run (``lora_rank``) keeps only
what it trains, by parameter name, in ``trainable.safetensors`` and its EMA in ``ema_trainable.pt``:
the frozen rest is the checkpoint it fine-tunes, which the run file names.
"""

from __future__ import annotations

import contextlib
import pickle
import re
import warnings
from pathlib import Path
from typing import TYPE_CHECKING

from recon.errors import InputError, one_line

if TYPE_CHECKING:  # pragma: no cover
    import torch

__all__ = [
    "complete_checkpoints",
    "is_lora",
    "latest_checkpoint",
    "load_weights",
    "read_trainer_state",
    "save_weights",
    "weights_to_export",
]

#: The typed fields of ``trainer_state.json``: (type, required). Optional ones are absent in older checkpoints.
STATE_FIELDS = {
    "global_step": (int, True),
    "losses": (list, True),
    "global_batch": (int, False),
    "config_hash": (str, False),
    "settings": (dict, False),
    "best_score": (float, False),
}

_STEP_FOLDER = re.compile(r"^step-(\d{8})$")


def complete_checkpoints(folder: Path) -> list[Path]:
    """The complete checkpoints in ``folder``, oldest first (a half-written one has another name)."""
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.iterdir() if _STEP_FOLDER.match(p.name) and (p / "trainer_state.json").is_file())


def latest_checkpoint(folder: Path, *, purpose: str = "to resume from") -> Path:
    """The newest complete checkpoint in ``folder`` (a run's ``checkpoints/``); none is an :class:`InputError`."""
    found = complete_checkpoints(folder)
    if not found:
        raise InputError(f"no complete checkpoint {purpose}", folder)
    return found[-1]


def read_trainer_state(checkpoint: Path) -> dict:
    """``checkpoint/trainer_state.json``, each field of :data:`STATE_FIELDS` checked for its type and range.

    Raises
    ------
    InputError
        Naming the file and the field: missing, damaged, of the wrong type, a negative step, losses that
        are not numbers.
    """
    from recon.io.structured import field, read_json

    path = Path(checkpoint) / "trainer_state.json"
    try:
        state = read_json(path)
    except InputError as error:
        raise InputError(f"not a complete checkpoint ({error.what})", path) from None
    if not isinstance(state, dict):
        raise InputError("not a complete checkpoint (a trainer state is a JSON object)", path)
    for name, (kind, required) in STATE_FIELDS.items():
        if required or state.get(name) is not None:
            field(state, name, kind, path)
    numbers = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in state["losses"])
    if state["global_step"] < 0 or not numbers:
        raise InputError("field global_step must be >= 0 and losses a list of numbers", path)
    return state


def is_lora(unet) -> bool:
    """Whether ``unet`` carries LoRA adapters (:func:`geowizard.training.model.add_lora`)."""
    return bool(getattr(unet, "peft_config", None))


def save_weights(unet, ema, folder: Path) -> None:
    """The weights of ``unet`` (and ``ema``, if any) into the checkpoint folder being written."""
    if not is_lora(unet):
        unet.save_pretrained(folder / "unet")
        if ema is not None:
            ema.save_pretrained(folder / "unet_ema")
        return
    import torch
    from safetensors.torch import save_file

    save_file({name: p.detach().contiguous().cpu() for name, p in _trained(unet)}, folder / "trainable.safetensors")
    if ema is not None:
        torch.save(ema.state_dict(), folder / "ema_trainable.pt")


def load_weights(unet, ema, folder: Path) -> None:
    """Restore what :func:`save_weights` wrote into ``unet`` (and ``ema``)."""
    if not is_lora(unet):
        from diffusers import UNet2DConditionModel

        unet.load_state_dict(_unet_weights(folder / "unet"))
        if ema is not None:
            from diffusers.training_utils import EMAModel

            with _quiet_diffusers():
                saved = EMAModel.from_pretrained(folder / "unet_ema", model_cls=UNet2DConditionModel)
            ema.load_state_dict(saved.state_dict())
        return
    import torch

    _load_trained(unet, folder / "trainable.safetensors")
    if ema is not None:
        ema.load_state_dict(torch.load(folder / "ema_trainable.pt", weights_only=True, map_location="cpu"))


def weights_to_export(unet, folder: Path, *, use_ema: bool = True) -> str:
    """Put the checkpoint's weights to export into ``unet`` (LoRA adapters merged away); returns "ema" or "raw"
    (raw where the run kept no EMA). A damaged checkpoint is an :class:`InputError` naming it."""
    try:
        return _weights_to_export(unet, folder, use_ema)
    except InputError:
        raise
    except (OSError, ValueError, RuntimeError, KeyError, pickle.UnpicklingError) as error:  # the loaders' own errors
        raise InputError(f"cannot load the checkpoint's weights ({one_line(error)})", folder) from None


def _weights_to_export(unet, folder: Path, use_ema: bool) -> str:
    import torch

    lora = is_lora(unet)
    has_ema = (folder / ("ema_trainable.pt" if lora else "unet_ema")).exists()
    chosen = "ema" if use_ema and has_ema else "raw"
    if not lora:
        unet.load_state_dict(_unet_weights(folder / ("unet_ema" if chosen == "ema" else "unet")))
        return chosen
    from geowizard.training.model import merge_lora

    _load_trained(unet, folder / "trainable.safetensors")
    if chosen == "ema":
        state = torch.load(folder / "ema_trainable.pt", weights_only=True, map_location="cpu")
        with torch.no_grad():
            for (_, parameter), shadow in zip(_trained(unet), state["shadow_params"], strict=True):
                parameter.copy_(shadow)
    merge_lora(unet)
    return chosen


def _unet_weights(folder: Path) -> dict:
    """The state dict of a saved UNet folder."""
    from diffusers import UNet2DConditionModel

    with _quiet_diffusers():
        return UNet2DConditionModel.from_pretrained(folder).state_dict()


@contextlib.contextmanager
def _quiet_diffusers():
    """diffusers warns about the EMA keys of an EMA folder's config and about its own EMA loading: expected here."""
    import diffusers.utils.logging

    level = diffusers.utils.logging.get_verbosity()
    diffusers.utils.logging.set_verbosity_error()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            yield
    finally:
        diffusers.utils.logging.set_verbosity(level)


def _trained(unet) -> list[tuple[str, torch.nn.Parameter]]:
    return [(name, p) for name, p in unet.named_parameters() if p.requires_grad]


def _load_trained(unet, path: Path) -> None:
    import torch
    from safetensors.torch import load_file

    saved, trained = load_file(path), dict(_trained(unet))
    if set(saved) != set(trained):
        raise InputError("these adapter weights belong to another model (their parameter names differ)", path)
    with torch.no_grad():
        for name, parameter in trained.items():
            parameter.copy_(saved[name])
