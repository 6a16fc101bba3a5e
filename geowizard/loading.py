"""Finding a GeoWizard checkpoint: a local folder, or the Hugging Face cache / Hub at a pinned revision.

Nothing is downloaded when ``HF_HUB_OFFLINE=1`` is set; without network
access the cache is used. When the checkpoint is in neither place the
error says how to download it.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

from recon.errors import InputError

#: The released checkpoint on the Hugging Face Hub.
DEFAULT_REPO_ID = "lemonaddie/geowizard"
#: Pinned revision of :data:`DEFAULT_REPO_ID`: the release layout with
#: ``image_encoder/model.safetensors``. The repository's ``unet`` weights were
#: re-uploaded after it, so later revisions give different predictions;
#: pass ``revision="main"`` to follow the repository.
DEFAULT_REVISION = "85be565717799bac9bfae5c3f82446b16c2a6b5b"
#: v2 takes its VAE, scheduler, tokenizer and text encoder from Stable Diffusion 2.
SD2_REPO_ID = "stabilityai/stable-diffusion-2"

V1_FOLDERS = ("unet", "vae", "scheduler", "image_encoder", "feature_extractor")
#: Weight formats that are never downloaded or loaded (they unpickle, and can run code): safetensors only.
PICKLED_WEIGHTS = ["*.bin", "*.ckpt", "*.pt", "*.pth", "*.pkl", "*.msgpack"]
V2_FOLDERS = ("unet_v2",)
SD2_FOLDERS = ("vae", "scheduler", "tokenizer", "text_encoder")


class CheckpointNotFoundError(FileNotFoundError):
    """The checkpoint is neither a local folder nor available from the Hugging Face cache or Hub."""


class CheckpointError(InputError):
    """A checkpoint folder is there, but a piece of it cannot be loaded (damaged, truncated, wrong format)."""


def locate_release(
    path_or_repo_id: "str | os.PathLike[str]",
    version: str,
    *,
    revision: str | None = DEFAULT_REVISION,
    base_path_or_repo_id: "str | os.PathLike[str]" = SD2_REPO_ID,
    base_revision: str | None = None,
    cache_dir: "str | os.PathLike[str] | None" = None,
) -> tuple[Path, "Path | None"]:
    """The local folders of a released checkpoint: GeoWizard's, and Stable Diffusion 2's for v2 (None for v1).

    v1 holds every part itself (:data:`V1_FOLDERS`); v2 holds only ``unet_v2``
    and takes the rest from ``base_path_or_repo_id`` (:data:`SD2_FOLDERS`).
    """
    if version == "v1":
        return resolve_checkpoint(path_or_repo_id, V1_FOLDERS, revision=revision, cache_dir=cache_dir), None
    if version == "v2":
        root = resolve_checkpoint(path_or_repo_id, V2_FOLDERS, revision=revision, cache_dir=cache_dir)
        return root, resolve_checkpoint(base_path_or_repo_id, SD2_FOLDERS, revision=base_revision, cache_dir=cache_dir)
    raise ValueError(f"version must be 'v1' or 'v2', got {version!r}")


def disable_loading_bars() -> None:
    """No per-file weight loading and saving bars from diffusers and transformers (a command shows its own)."""
    import diffusers.utils.logging
    import transformers.utils.logging

    diffusers.utils.logging.disable_progress_bar()
    transformers.utils.logging.disable_progress_bar()


def resolve_checkpoint(
    path_or_repo_id: "str | os.PathLike[str]",
    folders: Sequence[str],
    *,
    revision: str | None = None,
    cache_dir: "str | os.PathLike[str] | None" = None,
    what: str = "GeoWizard checkpoint",
    use: str = "pass that folder (--checkpoint FOLDER)",
) -> Path:
    """Return a local folder holding ``folders`` of the checkpoint.

    Parameters
    ----------
    path_or_repo_id : str or PathLike
        A local folder in the released layout, or a Hub repository id.
    folders : sequence of str
        Sub-folders that must be present (e.g. ``V1_FOLDERS``).
    revision : str, optional
        Hub revision (commit hash, branch or tag); ignored for local folders.
    cache_dir : str or PathLike, optional
        Hugging Face cache to use instead of the default.
    what, use : str
        For the message when it cannot be found: what it is, and how to use a downloaded folder.
    """
    local = Path(path_or_repo_id).expanduser()
    if local.is_dir():
        _check_folders(local, folders, str(local))
        return local
    repo_id = str(path_or_repo_id)
    if local.is_absolute() or repo_id.startswith(".") or repo_id.count("/") != 1:
        raise CheckpointNotFoundError(f"{repo_id}: no such {what} folder")
    root = _from_hub(repo_id, folders, revision, cache_dir, what, use)
    _check_folders(root, folders, f"{repo_id}@{revision or 'main'}")
    return root


def _from_hub(repo_id: str, folders: Sequence[str], revision: str | None, cache_dir, what: str, use: str) -> Path:
    """The cached snapshot if there is one; else a download when the Hub can be reached."""
    from huggingface_hub import constants

    patterns = [f"{folder}/*" for folder in folders] + ["model_index.json"]
    # The cache first (no network needed once downloaded), where the Hub cache has a folder for the repository
    # (its layout, models--{org}--{name}): looking costs the Hub client's import (about 0.4 s), paid by every
    # `recon-mesh --example` that falls back to its rendered cues.
    cached = Path(cache_dir or constants.HF_HUB_CACHE) / f"models--{repo_id.replace('/', '--')}"
    last_error: Exception | None = None
    downloaded = False
    for local_only in (True, False):
        if local_only and not cached.is_dir():
            continue
        if not local_only:  # the Hub is probed only when the cache could not answer
            downloaded = not constants.HF_HUB_OFFLINE and _may_reach(constants.ENDPOINT)
            if not downloaded:
                break
        from huggingface_hub import snapshot_download

        try:
            return Path(
                snapshot_download(
                    repo_id,
                    revision=revision,
                    allow_patterns=patterns,
                    ignore_patterns=PICKLED_WEIGHTS,
                    cache_dir=cache_dir,
                    local_files_only=local_only,
                )
            )
        except Exception as error:  # not cached, unknown revision, network failure: try the next way, then explain
            last_error = error
    reason = f" ({type(last_error).__name__}: {' '.join(str(last_error).split())[:200]})" if downloaded else ""
    raise CheckpointNotFoundError(_download_help(repo_id, revision, what, use) + reason) from last_error


def _may_reach(endpoint: str, timeout_s: float = 3.0) -> bool:
    """Whether the Hub may be reachable: without it the Hub client retries for about 25 s.

    Behind a proxy (``HTTPS_PROXY`` and friends) a direct connection says
    nothing, so the Hub client is left to try through the proxy.
    """
    import socket
    import urllib.request
    from urllib.parse import urlparse

    url = urlparse(endpoint)
    if urllib.request.getproxies().get(url.scheme) or urllib.request.getproxies().get("all"):
        return True
    try:
        with socket.create_connection(
            (url.hostname, url.port or (443 if url.scheme == "https" else 80)), timeout=timeout_s
        ):
            return True
    except OSError:
        return False


def _download_help(repo_id: str, revision: str | None, what: str, use: str) -> str:
    rev = f" --revision {revision}" if revision else ""
    return (
        f"{what} {repo_id}{'@' + revision[:7] if revision else ''} is not in the Hugging Face cache "
        f"and could not be downloaded. On a machine with internet access run "
        f"`hf download {repo_id}{rev} --local-dir FOLDER` and {use}, "
        f"or fill the cache with the same command without --local-dir."
    )


def _check_folders(root: Path, folders: Sequence[str], label: str) -> None:
    missing = [f for f in folders if not (root / f).is_dir()]
    if missing:
        raise CheckpointNotFoundError(
            f"{label} lacks {', '.join(missing)}: not a GeoWizard checkpoint in the "
            f"released layout (expected {', '.join(folders)})"
        )


def checkpoint_identity(*roots: Path) -> str:
    """A digest that changes whenever a file of the checkpoint folders changes.

    Built from every file's real path, size and modification time rather
    than its contents (gigabytes). In the Hugging Face cache the real path
    of a file is its blob, named by its content hash, so a cached snapshot's
    identity is its content.
    """
    import hashlib

    digest = hashlib.sha256()
    for root in roots:
        for path in sorted(Path(root).rglob("*")):
            if path.is_file():
                real = path.resolve()
                stat = real.stat()
                digest.update(f"{path.relative_to(root)}\0{real}\0{stat.st_size}\0{stat.st_mtime_ns}\n".encode())
    return digest.hexdigest()


def write_model_index(root: "str | os.PathLike[str]") -> Path:
    """The released v1 checkpoint's ``model_index.json`` (the reference pipeline's class and its parts)."""
    import json

    index = {
        "_class_name": "DepthNormalEstimationPipeline",
        "_diffusers_version": "0.25.0",
        "feature_extractor": ["transformers", "CLIPImageProcessor"],
        "image_encoder": ["transformers", "CLIPVisionModelWithProjection"],
        "scheduler": ["diffusers", "DDIMScheduler"],
        "unet": ["diffusers", "UNet2DConditionModel"],
        "vae": ["diffusers", "AutoencoderKL"],
    }
    path = Path(root) / "model_index.json"
    path.write_text(json.dumps(index, indent=2))
    return path
