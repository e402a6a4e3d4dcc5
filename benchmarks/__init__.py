"""Evaluations and benchmarks (make eval, make bench); each prints its figures and the peers'.

May import: anything in ``service`` and ``training``; nothing imports it.
"""
