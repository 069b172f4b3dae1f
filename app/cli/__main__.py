"""``python -m app.cli``: the ``softrig`` command."""
import sys

from app.cli import main

sys.exit(main())
