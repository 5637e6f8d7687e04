"""How much and how smoothly the filter changed the person's commands, from a run's log.

Command chatter: ||u_t - u_t-1|| over consecutive steps that both intervened while the nominal
stayed the same (a held key): what a tracking controller would turn into vibration. The
filter's deceleration towards a wall counts too (with alpha = 0.5 a speed the barrier caps
halves from tick to tick), so a smooth filter's chatter is that decay, not zero.

Numpy only (the campaign tables import it without Drake).
"""

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt


def command_chatter(table: Mapping[str, npt.ArrayLike], command_names: Sequence[str]) -> np.ndarray:
    """||u_t - u_t-1|| over consecutive steps that both intervened with the nominal unchanged
    (the filter's own jumps, not the person's), from `StepLogger.table()`."""
    if not len(command_names):
        return np.zeros(0)
    u = np.stack([np.asarray(table[f"command_{n}"], float) for n in command_names], axis=1)
    u0 = np.stack([np.asarray(table[f"nominal_{n}"], float) for n in command_names], axis=1)
    intervened = np.asarray(table["intervened"], float) > 0.5
    if len(u) < 2:
        return np.zeros(0)
    held = np.all(np.abs(np.diff(u0, axis=0)) <= 1e-9, axis=1)
    pairs = held & intervened[1:] & intervened[:-1]
    return np.linalg.norm(np.diff(u, axis=0), axis=1)[pairs]


def chatter_summary(chatter: npt.ArrayLike) -> dict[str, Any]:
    """metrics.json's chatter entries: p50, p90 and max of `command_chatter` (NaN when no
    pair of steps qualifies) and how many pairs there were."""
    chatter = np.asarray(chatter, float)
    n = len(chatter)
    return {
        "chatter_pairs": n,
        "chatter_p50": float(np.percentile(chatter, 50)) if n else math.nan,
        "chatter_p90": float(np.percentile(chatter, 90)) if n else math.nan,
        "chatter_max": float(chatter.max()) if n else math.nan,
    }


def command_names_of(table: Iterable[str]) -> list[str]:
    """The command names of a logged table (its `command_<name>` columns)."""
    return [k[len("command_") :] for k in table if k.startswith("command_")]
