"""Errors raised for bad user input; the command line prints them on one line."""


class InputError(ValueError):
    """The user's input cannot be matched (unreadable file, wrong size, bad range...)."""
