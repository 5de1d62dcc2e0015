"""Counted nouns in what the programs print: ``1 episode``, ``2 episodes``, ``0 retries``.

The one place for it, so that no message says "1 episodes" or hedges with "flow(s)".
"""

from __future__ import annotations


def plural(count: int, noun: str, plural_noun: str | None = None) -> str:
    """``count`` followed by ``noun``, in the plural unless ``count`` is 1.

    Parameters
    ----------
    count : int
        How many.
    noun : str
        The singular; its plural is ``noun + "s"`` unless ``plural_noun`` is given.
    plural_noun : str, optional
        An irregular plural, such as ``"retries"``.

    Returns
    -------
    str

    Examples
    --------
    >>> plural(1, "episode"), plural(0, "episode"), plural(12, "UAV")
    ('1 episode', '0 episodes', '12 UAVs')
    >>> plural(1, "retry", "retries"), plural(2, "retry", "retries")
    ('1 retry', '2 retries')
    """
    return f"{count} {noun if count == 1 else (plural_noun or noun + 's')}"
