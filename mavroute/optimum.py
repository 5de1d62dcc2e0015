"""The optimum every learner is measured against, and checks on paths.

Dijkstra on the per-hop delays of eq. (5) minimises the end-to-end delay of eq. (6) exactly,
which is objective (7). All functions take the (n, n) delay matrix of
:mod:`mavroute.topology`, indexed by node position, with ``inf`` where there is no link.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from .delay import check_delay_matrix, path_delay_s


@dataclass(frozen=True, slots=True)
class Route:
    """A path and its end-to-end delay; ``path`` is None when the destination is unreachable."""

    path: list[int] | None
    delay_s: float

    @property
    def reachable(self) -> bool:
        return self.path is not None

    @property
    def hops(self) -> int | None:
        return None if self.path is None else len(self.path) - 1


def _sparse(delay_s: np.ndarray) -> csr_matrix:
    """Delay matrix as a sparse graph; ``inf`` entries are absent edges."""
    finite = np.isfinite(delay_s)
    rows, cols = np.nonzero(finite)
    return csr_matrix((delay_s[rows, cols], (rows, cols)), shape=delay_s.shape)


class DelayGraph:
    """One delay matrix as a sparse graph, built once, for many Dijkstra queries on it.

    Building the sparse graph costs about as much as a query on it, so a recompute that asks
    several questions of one topology builds it once. A matrix with a NaN or negative entry
    raises ValueError (:func:`~mavroute.delay.check_delay_matrix`): SciPy's Dijkstra would
    give a wrong route or abort the process on it.

    Examples
    --------
    >>> import numpy as np
    >>> inf = np.inf
    >>> g = DelayGraph(np.array([[inf, 1.0, 5.0], [1.0, inf, 1.0], [5.0, 1.0, inf]]))
    >>> g.route(0, 2)
    Route(path=[0, 1, 2], delay_s=2.0)
    >>> g.delays_to(2).tolist()
    [2.0, 1.0, 0.0]
    """

    def __init__(self, delay_s: np.ndarray):
        check_delay_matrix(delay_s)
        self.delay_s = delay_s
        self._forward = _sparse(delay_s)
        self._reverse: csr_matrix | None = None

    def route(self, source: int, destination: int) -> Route:
        """The least-delay path from ``source`` to ``destination`` (see :func:`optimal_route`)."""
        if source == destination:
            return Route([source], 0.0)
        dist, pred = dijkstra(self._forward, directed=True, indices=source,
                              return_predecessors=True)
        if not np.isfinite(dist[destination]):
            return Route(None, float("inf"))
        path = [destination]
        while path[-1] != source:
            path.append(int(pred[path[-1]]))
        path.reverse()
        return Route(path, float(dist[destination]))

    def delays_to(self, destination: int) -> np.ndarray:
        """The optimal remaining delay from every node to ``destination`` (see :func:`delays_to`)."""
        if self._reverse is None:
            self._reverse = self._forward.T.tocsr()
        return dijkstra(self._reverse, directed=True, indices=destination)


def optimal_route(delay_s: np.ndarray, source: int, destination: int) -> Route:
    """The least-delay path from ``source`` to ``destination`` (Dijkstra, directed).

    Parameters
    ----------
    delay_s : ndarray, shape (n, n)
        T_ij of eq. (5), ``inf`` where there is no link. T_ij may differ from T_ji.
    source, destination : int
        Node indices.

    Returns
    -------
    Route
        ``Route(None, inf)`` when the destination cannot be reached.

    Examples
    --------
    >>> import numpy as np
    >>> inf = np.inf
    >>> d = np.array([[inf, 1.0, 5.0], [1.0, inf, 1.0], [5.0, 1.0, inf]])
    >>> optimal_route(d, 0, 2)
    Route(path=[0, 1, 2], delay_s=2.0)
    """
    return DelayGraph(delay_s).route(source, destination)


def delays_to(delay_s: np.ndarray, destination: int) -> np.ndarray:
    """The optimal remaining delay from every node to ``destination`` (``inf`` if unreachable).

    One Dijkstra on the reversed graph. Entry ``destination`` is 0.
    """
    return DelayGraph(delay_s).delays_to(destination)


def is_loop_free(path: Sequence[int]) -> bool:
    """True when no node appears twice on ``path``."""
    return len(set(path)) == len(path)


def is_valid_path(delay_s: np.ndarray, path: Sequence[int] | None, source: int,
                  destination: int) -> bool:
    """True when ``path`` runs from source to destination over existing links, loop-free."""
    if not path or path[0] != source or path[-1] != destination:
        return False
    return is_loop_free(path) and np.isfinite(path_delay_s(delay_s, path))


def optimality_gap(delay_s: float, optimal_delay_s: float) -> float:
    """Relative excess delay over the optimum: 0.0 means optimal, 0.01 means 1 % slower."""
    if optimal_delay_s == 0:
        return 0.0 if delay_s == 0 else float("inf")
    return delay_s / optimal_delay_s - 1.0
