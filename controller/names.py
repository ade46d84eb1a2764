"""The names a user types and files record: the two tasks and the learning methods.

String enums, so a name read from a command line, a policy file or a config compares
equal to its member and is written out as the plain string.
"""

from __future__ import annotations

from enum import StrEnum


class Task(StrEnum):
    """A behaviour the robot learns."""

    WALL_FOLLOWING = "wall-following"
    DOOR_TRAVERSAL = "door-traversal"


class Method(StrEnum):
    """A learning method: the paper's, its TTD baseline, and the ablations of the paper's."""

    RLGA = "rlga"
    TTD = "ttd"
    RLGA_NO_MARKOV = "rlga-no-markov"
    RLGA_NO_QBIAS = "rlga-no-qbias"
    RLGA_NO_GA = "rlga-no-ga"


#: Every task name, in the order the CLI lists them.
TASKS: tuple[str, ...] = tuple(Task)
#: Every method name, in the order the CLI lists them.
METHODS: tuple[str, ...] = tuple(Method)
#: The methods a robot can learn with on line (``run --learn``): the ablations are for benches.
ONLINE_METHODS: tuple[str, ...] = (Method.RLGA, Method.TTD)
