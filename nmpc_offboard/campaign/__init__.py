"""Monte-Carlo robustness campaigns: many flights over drawn vehicles, faults and noise.

``spec`` reads the TOML spec, ``expand`` turns it into concrete runs (seeds, draws, keys),
``runner`` flies one run (in-process, or ``sitl`` over MAVLink through ``sitl``), ``execute``
spreads the runs over Dask workers or runs them serially, ``store`` keeps the rows in Parquet
and ``summary``/``plots`` condense them. ``nmpc-offboard campaign`` (nmpc_offboard.cli.campaign)
is the command; docs/campaigns.md the guide.
"""
