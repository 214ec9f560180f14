"""Errors the command line turns into exit status 2 with one clear line."""


class InputError(ValueError):
    """Bad input from the user: a missing file, an invalid scene, a video without markers."""
