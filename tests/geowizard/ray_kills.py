"""Ray workers that die on chosen inputs, for real (SIGKILL of their own process), with no hook in the product.

Ray runs :func:`install` in every worker process it starts (``worker_process_setup_hook`` of the test cluster,
``tests/conftest.py``). It wraps Pillow's ``Image.open``: a worker that opens an input the plan names kills
itself there, after the batch runner recorded the attempt and before any output. The worker dies on the item
itself, whatever the machine's load, where a thread of the test that watched the attempt files and killed the
worker could be too late on a busy machine (the item finished before the thread looked).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

#: The environment variable that names the plan's folder in the workers.
PLAN_FOLDER = "GEOWIZARD_RECON_TEST_KILL_PLAN"


class KillPlan:
    """The inputs on which workers die, by file name: ``times`` deaths each (then the item runs normally)."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        folder.mkdir(parents=True, exist_ok=True)

    def kill(self, name: str, times: int) -> None:
        plan = self._plan()
        plan[name] = times
        (self.folder / "plan.tmp").write_text(json.dumps(plan))
        (self.folder / "plan.tmp").replace(self.folder / "plan.json")

    def killed(self) -> list[str]:
        """The inputs workers died on, in order (one line per death)."""
        log = self.folder / "killed.log"
        return log.read_text().split() if log.is_file() else []

    def clear(self) -> None:
        for path in self.folder.iterdir():
            path.unlink()

    def _plan(self) -> dict:
        path = self.folder / "plan.json"
        return json.loads(path.read_text()) if path.is_file() else {}


def install() -> None:
    """Ray's worker setup hook: make ``PIL.Image.open`` die on the plan's inputs (no plan folder: nothing)."""
    folder = os.environ.get(PLAN_FOLDER)
    if not folder:
        return
    from PIL import Image

    plan = KillPlan(Path(folder))
    original = Image.open

    def open_or_die(fp, *args, **kwargs):
        name = os.path.basename(os.fspath(fp)) if isinstance(fp, (str, os.PathLike)) else None
        if name is not None and _claim_death(plan, name):
            os.kill(os.getpid(), 9)  # SIGKILL: no cleanup, as the out-of-memory killer does it
        return original(fp, *args, **kwargs)

    Image.open = open_or_die


def _claim_death(plan: KillPlan, name: str) -> bool:
    """Whether this worker dies now on ``name``: one of the plan's deaths for it that no worker has claimed yet."""
    times = plan._plan().get(name, 0)
    for death in range(times):
        try:  # O_EXCL: two workers can never claim the same death
            os.close(os.open(plan.folder / f"death-{name}-{death}", os.O_CREAT | os.O_EXCL | os.O_WRONLY))
        except FileExistsError:
            continue
        with open(plan.folder / "killed.log", "a") as log:
            log.write(Path(name).stem + "\n")
            log.flush()
            os.fsync(log.fileno())
        return True
    return False
