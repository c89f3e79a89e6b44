"""``python -m groundstation.ui`` (see :mod:`groundstation.ui.cli`)."""

from groundstation.ui.cli import main

raise SystemExit(main())
