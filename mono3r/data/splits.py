"""Which synthetic seeds are for what: the one place that says so.

``mono3r.data.synthetic`` scenes are deterministic in their seed, so a split is a seed range.
Everything we train uses seeds in ``TRAIN`` only; evaluation and the committed examples use
their own disjoint ranges inside ``[0, 1_000_000)``; seeds ``>= 1_000_000`` are never used by
anything in this repository (held-out checks outside it draw from there).
"""

from __future__ import annotations

TRAIN = range(0, 900_000)
EVAL = range(900_000, 950_000)
EXAMPLES = range(950_000, 1_000_000)
NEVER_USED_FROM = 1_000_000

SPLITS = {"train": TRAIN, "eval": EVAL, "examples": EXAMPLES}


def check_seeds(split: str, first: int, count: int) -> range:
    """Seeds ``first .. first + count - 1`` if they all lie in ``split``; else a ``ValueError``."""
    if split not in SPLITS:
        raise ValueError(f"split {split!r}: expected one of {sorted(SPLITS)}")
    r = SPLITS[split]
    seeds = range(first, first + count)
    if count < 0 or (count and (seeds[0] not in r or seeds[-1] not in r)):
        raise ValueError(
            f"seeds {first}..{first + count - 1} leave the {split} range [{r.start}, {r.stop}) "
            f"(train, eval and example seeds must not mix; seeds >= {NEVER_USED_FROM} are never used)"
        )
    return seeds
