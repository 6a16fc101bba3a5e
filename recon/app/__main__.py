"""``python -m recon.app``: the same as ``recon-app``."""

import sys

from recon.app.cli import main

sys.exit(main())
