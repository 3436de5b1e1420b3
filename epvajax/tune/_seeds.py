"""The seed rule of gradient tuning: tuning and evaluation never share disturbance draws.

Tuning draws its disturbance seeds below :data:`EVAL_SEED_MIN`; evaluations use seeds from
it up, so that a tuned controller is never judged on the draws it was tuned on.
"""

from __future__ import annotations

from .._errors import EpvaError

#: The first seed an evaluation may use; tuning seeds are below it.
EVAL_SEED_MIN = 10_000


def _ints(seeds, what):
    out = []
    for s in seeds:
        if isinstance(s, bool) or not isinstance(s, int) or s < 0:
            raise EpvaError(f"{what}: seeds must be non-negative integers, got {s!r}")
        out.append(int(s))
    if not out:
        raise EpvaError(f"{what}: at least one seed is needed")
    return tuple(out)


def tuning_seeds(seeds, what="tuning") -> tuple:
    """Check that every seed is an integer in ``[0, EVAL_SEED_MIN)``. **Returns** a tuple;
    raises :class:`~epvajax.EpvaError` naming the first bad one."""
    out = _ints(seeds, what)
    bad = [s for s in out if s >= EVAL_SEED_MIN]
    if bad:
        raise EpvaError(f"{what}: seed {bad[0]} is an evaluation seed; tuning seeds are "
                        f"< {EVAL_SEED_MIN}")
    return out


def evaluation_seeds(seeds, what="evaluation") -> tuple:
    """Check that every seed is an integer ``>= EVAL_SEED_MIN``. **Returns** a tuple; raises
    :class:`~epvajax.EpvaError` naming the first bad one."""
    out = _ints(seeds, what)
    bad = [s for s in out if s < EVAL_SEED_MIN]
    if bad:
        raise EpvaError(f"{what}: seed {bad[0]} is a tuning seed; evaluation seeds are "
                        f">= {EVAL_SEED_MIN}")
    return out
