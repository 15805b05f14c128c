"""Errors raised for bad input."""


class DataError(ValueError):
    """Bad input data: the message names the file or slot and what is wrong."""


class FitError(DataError):
    """A model fit whose result is not to be trusted (a face placed backwards, a failed placement)."""
