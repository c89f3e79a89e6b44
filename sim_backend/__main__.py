"""``python -m sim_backend``: the same as ``python -m sim_backend.backend``."""

from sim_backend.backend import main

raise SystemExit(main())
