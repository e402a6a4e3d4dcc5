"""Developer tools run by ``make``: the docs check. Not part of the wheel.

May import: ``service`` (to parse the command lines the docs show); nothing imports it but tests.
"""
