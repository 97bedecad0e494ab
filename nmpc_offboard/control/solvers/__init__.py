"""Solver backends for the transcribed Problem 1: the interface and registry, IPOPT, the
paper-style Opti baseline, fatrop, real-time iteration and its generated C."""
