"""``python -m sim.closedloop.surrogate``: see :mod:`sim.closedloop.surrogate.cli`."""

from sim.closedloop.surrogate.cli import main

raise SystemExit(main())
