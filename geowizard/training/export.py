"""A trained UNet written in the released layout, so that ``GeoWizardPipeline.from_pretrained`` loads it (spec R6).

v1: ``model_index.json``, ``unet/``, ``vae/``, ``scheduler/`` (DDIM, v-prediction), ``image_encoder/``
and ``feature_extractor/``; v2: ``unet_v2/`` only (the Stable Diffusion 2 base supplies the rest, as
for the release). By default the EMA weights are exported, as the released ``unet/`` is the EMA copy.
``training_info.json`` records where the weights come from, and ``README.md`` is its model card (as diffusers
and the Hugging Face Hub expect one). The folder appears complete or not at all.
"""

from __future__ import annotations

import copy
import json
import os
from pathlib import Path

from geowizard.loading import write_model_index
from geowizard.training.config import RELEASED_UNET
from recon.errors import InputError
from recon.io.outputs import atomic_folder

__all__ = ["export_release", "make_ema", "trained_parameters"]

#: Keys diffusers' EMAModel adds to a UNet config, which the released config does not have.
EMA_KEYS = ("decay", "inv_gamma", "min_decay", "optimization_step", "power", "update_after_step", "use_ema_warmup")


def make_ema(unet, *, max_decay: float = 0.9999):
    """diffusers' EMAModel of the trained parameters of ``unet``, with the reference's settings: decay
    min(max_decay, n / (n + 9)) at optimiser step n. Step, store and restore it with :func:`trained_parameters`.

    Under LoRA it follows the adapters (and the other trained tensors) only, and is saved as a state dict.
    """
    from diffusers.training_utils import EMAModel

    from geowizard.training.checkpoint import is_lora

    if is_lora(unet):
        return EMAModel(trained_parameters(unet), decay=max_decay)
    return EMAModel(trained_parameters(unet), decay=max_decay, model_cls=type(unet), model_config=unet.config)


def trained_parameters(unet) -> list:
    """The parameters of ``unet`` that training changes (all of them, or LoRA's), in a fixed order."""
    return [parameter for parameter in unet.parameters() if parameter.requires_grad]


def export_release(
    pipe, out: "str | os.PathLike[str]", *, ema=None, info: dict | None = None, overwrite: bool = False
) -> Path:
    """Write ``pipe`` (the training pipeline, :func:`geowizard.training.step.training_pipeline`) to ``out``.

    Parameters
    ----------
    pipe : GeoWizardPipeline
    out : path
        A folder that does not exist yet (``overwrite=True`` replaces one).
    ema : EMAModel, optional
        Its weights are exported instead of the UNet's own (which are left unchanged).
    info : dict, optional
        Provenance for ``training_info.json`` (steps, config hash, data manifests, ...).
    """
    out = Path(out)
    if out.exists() and not overwrite:
        raise InputError("the export folder exists already (choose another, or overwrite)", out)
    version = pipe.config.version
    with atomic_folder(out, replace=overwrite) as staging:
        _save_unet(pipe.unet, staging / RELEASED_UNET[version], ema)
        if version == "v1":
            pipe.vae.save_pretrained(staging / "vae")
            pipe.scheduler.save_pretrained(staging / "scheduler")
            pipe.image_encoder.save_pretrained(staging / "image_encoder")
            pipe.feature_extractor.save_pretrained(staging / "feature_extractor")
            write_model_index(staging)
        record = {"version": version, "weights": "ema" if ema is not None else "raw", **(info or {})}
        if ema is not None:
            record["ema_optimization_step"] = ema.optimization_step
        (staging / "training_info.json").write_text(json.dumps(record, indent=2, default=str))
        (staging / "README.md").write_text(model_card(record))
    return out


def model_card(record: dict) -> str:
    """A Hub-style model card (YAML front matter, then Markdown) of an exported model and its training record."""
    rows = "\n".join(f"| {key} | {json.dumps(value, default=str)} |" for key, value in record.items())
    return f"""---
library_name: diffusers
pipeline_tag: depth-estimation
tags: [geowizard, depth-estimation, surface-normals, geowizard-recon]
---

# GeoWizard ({record["version"]}), trained with geowizard-recon

Joint depth and surface-normal prediction (Fu et al., GeoWizard, ECCV 2024), in the released layout:

```python
from geowizard import GeoWizardPipeline

pipe = GeoWizardPipeline.from_pretrained("path/to/this/folder")
prediction = pipe(image, domain="indoor")       # prediction.depth (affine, [0, 1]), prediction.normal (OpenCV)
```

or `recon-mesh photo.jpg photo.ply --checkpoint path/to/this/folder`.

## Training record

| field | value |
|---|---|
{rows}

`training_info.json` holds the same record.
"""


def _save_unet(unet, folder: Path, ema) -> None:
    """The UNet (or its EMA weights) with the released config: no EMA keys, no LoRA adapters."""
    from geowizard.training.checkpoint import is_lora

    if is_lora(unet):  # merged in a copy: the training model keeps its adapters
        from geowizard.training.model import merge_lora

        unet = copy.deepcopy(unet)
        if ema is not None:
            ema.copy_to(trained_parameters(unet))
            ema = None
        merge_lora(unet)
    if ema is not None:
        ema.store(trained_parameters(unet))
        ema.copy_to(trained_parameters(unet))
    try:
        unet.save_pretrained(folder)
    finally:
        if ema is not None:
            ema.restore(trained_parameters(unet))
    config_path = folder / "config.json"
    config = json.loads(config_path.read_text())
    config_path.write_text(json.dumps({k: v for k, v in config.items() if k not in EMA_KEYS}, indent=2))
