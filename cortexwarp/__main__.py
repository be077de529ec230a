"""``python -m cortexwarp``: the command (see :mod:`cortexwarp.cli`)."""

from .cli import main

raise SystemExit(main())
