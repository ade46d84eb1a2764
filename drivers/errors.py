"""The root of the project's typed errors.

It lives in ``drivers`` because ``drivers`` is the bottom of the import graph
(controller -> sim -> drivers): every package can raise and catch it, and the CLI
turns any of them into one line on stderr and a non-zero exit.
"""


class NomadLearnError(Exception):
    """Base class of every error a user can act on (bad input, lost hardware, ...)."""
