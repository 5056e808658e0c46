"""``python -m oed``: the same as the ``oed`` command."""
import sys

from .cli import main

sys.exit(main())
