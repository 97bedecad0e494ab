"""``python -m nmpc_offboard`` runs the ``nmpc-offboard`` CLI."""

from nmpc_offboard.cli import main

raise SystemExit(main())
