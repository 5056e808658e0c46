"""``python -m oed``: the same as the ``oed`` command."""
import sys

from oed.app.cli import main

sys.exit(main())
