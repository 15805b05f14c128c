"""Errors raised for bad input."""


class DataError(ValueError):
    """Bad input data: the message names the file or slot and what is wrong."""
