"""A prediction cache that cannot lie: entries keyed on the image's content and every predictor setting.

``recon-cues`` keeps GeoWizard's predictions in ``OUT/.cue_cache/`` so an
interrupted export resumes without predicting again. An entry is the
``.npz`` file ``<key>.npz``, where the key is a SHA-256 of the image file's
bytes and of the settings (checkpoint identity, revision, model version,
steps, ensemble size, seed, domain, processing resolution, dtype, toolkit
version). An entry is used only when its stored settings equal the
current ones and its arrays have the image's size, the right dtype and
finite values; anything else (another run's entry, a damaged or foreign
file) is ignored and predicted again, with a warning.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import os
from pathlib import Path

import numpy as np

from recon.io.atomic import write_bytes_atomic
from recon.io.outputs import make_folder

log = logging.getLogger("recon")


class PredictionCache:
    """Cached (depth, normals) per image under ``folder``, valid only for ``settings``.

    Parameters
    ----------
    folder : path-like
        Created on the first :meth:`save`.
    settings : dict
        JSON-serialisable; everything the prediction depends on.
    """

    def __init__(self, folder: "str | os.PathLike[str]", settings: dict) -> None:
        self.folder = Path(folder)
        self.settings_json = json.dumps(settings, sort_keys=True, default=str)
        # Each image is hashed once per version of the file: an export reads every frame in several passes.
        self._keys: dict[tuple, str] = {}

    def __repr__(self) -> str:
        return f"PredictionCache({str(self.folder)!r})"

    def key(self, image_path: "str | os.PathLike[str]") -> str:
        stat = os.stat(image_path)
        version = (os.path.abspath(image_path), stat.st_dev, stat.st_ino, stat.st_size, stat.st_mtime_ns)
        if version not in self._keys:
            digest = hashlib.sha256(self.settings_json.encode())
            with open(image_path, "rb") as f:
                for block in iter(lambda: f.read(1 << 20), b""):
                    digest.update(block)
            self._keys[version] = digest.hexdigest()
        return self._keys[version]

    def path(self, image_path: "str | os.PathLike[str]") -> Path:
        return self.folder / f"{self.key(image_path)}.npz"

    def load(
        self, image_path: "str | os.PathLike[str]", shape: tuple[int, int]
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """(depth (H, W) float32, normals (H, W, 3) float32 OpenCV frame), or None when there is no valid entry."""
        path = self.path(image_path)
        if not path.is_file():
            return None
        try:
            with np.load(path, allow_pickle=False) as entry:
                settings = str(entry["settings"])
                depth, normals = entry["depth"], entry["normals"]
        except Exception as error:  # a damaged, truncated, pickled or foreign file: never trusted
            log.warning(
                "ignoring the damaged cache entry %s (%s); predicting again",
                path.name,
                " ".join(str(error).split())[:120],
            )
            return None
        valid = (
            settings == self.settings_json
            and depth.shape == tuple(shape)
            and depth.dtype == np.float32
            and normals.shape == tuple(shape) + (3,)
            and normals.dtype == np.float32
            and np.isfinite(depth).all()
            and np.isfinite(normals).all()
        )
        if not valid:
            log.warning("ignoring the cache entry %s (other settings or another image); predicting again", path.name)
            return None
        return depth, normals

    def save(self, image_path: "str | os.PathLike[str]", depth: np.ndarray, normals: np.ndarray) -> Path:
        make_folder(self.folder)
        buffer = io.BytesIO()
        np.savez(
            buffer,
            settings=np.array(self.settings_json),
            depth=np.asarray(depth, np.float32),
            normals=np.asarray(normals, np.float32),
        )
        path = self.path(image_path)
        write_bytes_atomic(path, buffer.getvalue())
        return path
