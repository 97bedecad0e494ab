"""``python -m flight_logs`` runs the ``flight-log`` CLI."""

from flight_logs.cli import main

raise SystemExit(main())
