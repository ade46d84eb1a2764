"""``--grid NAME=V1,V2,...``: a grid over the fields of
:class:`~controller.learning.api.LearnerSettings`, names and values checked.

A name is a field of a settings group (``k_back``, ``mutation_temperature``: each is the
name of one field in one group) or a group and field (``cycle.k_back``), or a top-level
field (``use_ga``). A value is read as the field's type: a whole number, a number, a
truth value (true/false, on/off, yes/no, 1/0), ``none`` where the field may be None, and
a list of numbers separated by ``/`` for a tuple (``actions_deg_s=-40/0/40``).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import types
import typing
from dataclasses import dataclass
from typing import Any

from controller.learning.api import (
    LearnerSettings,
    SettingsError,
    check_actions,
    check_contact_margin,
    check_near_miss,
    check_progress,
)

#: Set by a flag of its own, which a grid must not contradict.
NOT_IN_A_GRID = {"cycle.max_robot_s": "--max-minutes"}

_UNLISTED = {p.rpartition(".")[2] for p in NOT_IN_A_GRID}
_TRUE = {"true", "on", "yes", "1"}
_FALSE = {"false", "off", "no", "0"}


class GridError(SettingsError):
    """A ``--grid`` that names no setting, or gives a value its setting cannot take."""


@dataclass(frozen=True)
class _Field:
    path: str  # "cycle.k_back" or "use_ga"
    kind: Any


def _fields() -> dict[str, _Field]:
    """Every grid name, bare and dotted, with its field; an ambiguous bare name is left out."""
    out: dict[str, _Field] = {}
    bare: dict[str, list[_Field]] = {}
    hints = typing.get_type_hints(LearnerSettings)
    for f in dataclasses.fields(LearnerSettings):
        kind = hints[f.name]
        if dataclasses.is_dataclass(kind):
            sub_hints = typing.get_type_hints(kind)
            for sf in dataclasses.fields(kind):
                field = _Field(f"{f.name}.{sf.name}", sub_hints[sf.name])
                out[field.path] = field
                bare.setdefault(sf.name, []).append(field)
        else:
            out[f.name] = _Field(f.name, kind)
    for name, found in bare.items():
        if len(found) == 1 and name not in out:
            out[name] = found[0]
    return out


FIELDS = _fields()


def _parse(text: str, kind: Any, what: str) -> Any:
    """``text`` as a value of ``kind``."""
    t = text.strip()
    args = typing.get_args(kind)
    if isinstance(kind, types.UnionType) and type(None) in args:
        if t.lower() == "none":
            return None
        (inner,) = (a for a in args if a is not type(None))
        return _parse(t, inner, what)
    if kind is bool:
        if t.lower() in _TRUE:
            return True
        if t.lower() in _FALSE:
            return False
        raise GridError(f"{what}: expected true or false, got {text!r}")
    if kind is int:
        try:
            value = int(t)
        except ValueError:
            raise GridError(f"{what}: expected a whole number, got {text!r}") from None
        if value < 0:
            raise GridError(f"{what}: expected a whole number of 0 or more, got {text!r}")
        return value
    if kind is float:
        try:
            number = float(t)
        except ValueError:
            raise GridError(f"{what}: expected a number, got {text!r}") from None
        if not math.isfinite(number):
            raise GridError(f"{what}: expected a finite number, got {text!r}")
        return number
    if typing.get_origin(kind) is tuple:
        numbers = tuple(_parse(part, float, what) for part in t.split("/"))
        if Ellipsis not in args and len(numbers) != len(args):
            raise GridError(f"{what}: expected {len(args)} numbers joined by /, got {text!r}")
        return numbers
    raise GridError(f"{what}: a setting a grid cannot take")


def _check(path: str, value: Any, what: str) -> Any:
    """The rules a setting has beyond its type (one implementation each, reused)."""
    if path == "actions_deg_s":
        return check_actions(value, what)
    if path == "cycle.progress_m":
        return check_progress(value, what)
    if path == "cycle.contact_margin_m":
        return check_contact_margin(value, what)
    if path == "task.near_miss_m":
        return check_near_miss(value, what)
    if path == "cycle.perception_noise" and value < 0.0:
        raise GridError(f"{what}: a noise fraction of 0 or more, got {value}")
    return value


@dataclass(frozen=True)
class GridAxis:
    """One ``--grid``: the setting and its values, as given and as parsed."""

    name: str
    path: str
    texts: tuple[str, ...]
    values: tuple[Any, ...]


def parse_grid(text: str) -> GridAxis:
    """One ``--grid NAME=V1,V2,...``.

    Raises:
        GridError: one line naming the setting or value and what was expected.
    """
    name, sep, rest = text.partition("=")
    name = name.strip()
    if not sep or not name:
        raise GridError(f"--grid {text!r}: expected NAME=V1,V2,... such as k_back=5,10,20")
    field = FIELDS.get(name)
    if field is None:
        raise GridError(
            f"--grid {name}: not a learner setting; expected one of "
            f"{', '.join(sorted(n for n in FIELDS if '.' not in n and n not in _UNLISTED))} "
            "(or group.name, such as cycle.k_back)"
        )
    if field.path in NOT_IN_A_GRID:
        raise GridError(f"--grid {name}: set by {NOT_IN_A_GRID[field.path]}, not in a grid")
    texts = tuple(v.strip() for v in rest.split(","))
    if not all(texts):
        raise GridError(f"--grid {text!r}: a value is empty; expected NAME=V1,V2,...")
    what = f"--grid {name}"
    values = tuple(_check(field.path, _parse(t, field.kind, what), what) for t in texts)
    if len(set(values)) != len(values):
        raise GridError(f"--grid {name}: a value is given twice")
    return GridAxis(name, field.path, texts, values)


def check_axes(axes: list[GridAxis]) -> None:
    """Each setting in one ``--grid`` at most."""
    paths = [a.path for a in axes]
    for p in paths:
        if paths.count(p) > 1:
            raise GridError(f"--grid: {p} is in more than one --grid")


def with_value(settings: LearnerSettings, path: str, value: Any) -> LearnerSettings:
    """``settings`` with the field at ``path`` set to ``value``."""
    group, _, name = path.rpartition(".")
    if not group:
        return dataclasses.replace(settings, **{name: value})
    part = dataclasses.replace(getattr(settings, group), **{name: value})
    return dataclasses.replace(settings, **{group: part})


def grid_cells(
    base: LearnerSettings, axes: list[GridAxis]
) -> list[tuple[tuple[tuple[str, str], ...], LearnerSettings]]:
    """Every cell of the grid: its settings as given (name, value text) and the learner
    settings, ``base`` with the cell's values; the first axis varies slowest."""
    cells = []
    for combo in itertools.product(*(range(len(a.values)) for a in axes)):
        settings = base
        names = []
        for axis, i in zip(axes, combo, strict=True):
            settings = with_value(settings, axis.path, axis.values[i])
            names.append((axis.name, axis.texts[i]))
        cells.append((tuple(names), settings))
    return cells
