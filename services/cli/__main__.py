"""``python -m services.cli``: the ``helixlab`` command."""

import sys

from services.cli import main

sys.exit(main())
