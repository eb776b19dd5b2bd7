"""The one error type the runtime raises for input a user can fix."""


class InputError(ValueError):
    """Bad input (cloud, query, resolution, region, file): the message says what to change."""
