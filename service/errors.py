"""The error types the runtime raises for input a user can fix."""


class InputError(ValueError):
    """Bad input (cloud, query, resolution, region, file): the message says what to change."""


class NoSurfaceError(InputError):
    """The reconstruction found no surface (the mesh would have no faces): the points do not
    enclose a volume the model can see, e.g. they are coplanar or far too sparse."""
