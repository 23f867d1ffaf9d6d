"""``python -m p2v_vae``: the ``p2v-vae`` command."""

import sys

from .cli import main

sys.exit(main())
