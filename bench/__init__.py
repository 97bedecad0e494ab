"""Benchmarks and long runs (``python bench/NAME.py``); they share the tests' harness in
:mod:`tests.support` (the virtual-clock flights, the process helpers)."""
