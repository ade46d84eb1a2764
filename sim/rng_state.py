"""A numpy generator's state in a form msgpack can hold, and back.

Checkpoints carry the state of every generator a run draws from (the learner's, the
twin's sensor noise), so that a resumed run draws the same numbers the killed one would
have. A PCG64 state holds 128-bit integers, beyond msgpack's 64: they travel as decimal
strings.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np


def _out(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _out(x) for k, x in v.items()}
    if isinstance(v, int) and not isinstance(v, bool):
        return str(v)
    return v


def _in(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _in(x) for k, x in v.items()}
    if isinstance(v, str) and v.isdigit():
        return int(v)
    return v


def rng_state_out(state: Mapping[str, Any]) -> dict[str, Any]:
    """A bit generator's ``state`` (``rng.bit_generator.state``), integers as decimal
    strings."""
    return {k: _out(v) for k, v in state.items()}


def rng_state_in(rng: np.random.Generator, state: object) -> None:
    """Set ``rng`` to a state written by :func:`rng_state_out`.

    Raises:
        ValueError: ``state`` is not the state of ``rng``'s kind of bit generator.
    """
    if not isinstance(state, dict):
        raise ValueError("a generator state must be a map")
    try:
        rng.bit_generator.state = _in(state)
    except (TypeError, KeyError, ValueError, OverflowError) as exc:
        raise ValueError(f"not a state of this generator ({exc})") from None
