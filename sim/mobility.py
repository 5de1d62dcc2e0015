"""Where each UAV is: random-waypoint mobility in the paper's area (Sec. IV-A), sans-IO.

Every UAV flies in a straight line at a constant speed towards a waypoint drawn uniformly in
the box (``area_m`` x ``area_m`` at an altitude in ``altitude_m``), then draws the next one
(no pause). Speed 0 is a static swarm. Positions are local ENU metres: x east, y north, z up.
All UAVs move in one vectorised step, so 250 of them cost the same few array operations as 20.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class Area:
    """The flight box. The defaults are the paper's: 1 km x 1 km at 130-140 m (Sec. IV-A)."""

    size_m: float = 1000.0
    altitude_min_m: float = 130.0
    altitude_max_m: float = 140.0

    def sample_m(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``n`` points uniform in the box, shape (n, 3)."""
        xy = rng.uniform(0.0, self.size_m, size=(n, 2))
        z = rng.uniform(self.altitude_min_m, self.altitude_max_m, size=(n, 1))
        return np.hstack([xy, z])


class RandomWaypoint:
    """Random-waypoint mobility for ``n`` UAVs at one common speed.

    Parameters
    ----------
    positions_m : array-like, shape (n, 3)
        Start positions, ENU metres.
    speed_mps : float
        Ground speed of every UAV; 0 keeps the swarm static.
    rng : numpy.random.Generator
        Source of the waypoints (seed it for a reproducible flight).
    area : Area
        The box the waypoints are drawn in.

    Examples
    --------
    >>> import numpy as np
    >>> m = RandomWaypoint([[0.0, 0.0, 130.0]], speed_mps=10.0, rng=np.random.default_rng(0))
    >>> m.step(1.0)
    >>> round(float(np.linalg.norm(m.positions_m[0] - [0.0, 0.0, 130.0])), 6)
    10.0
    """

    def __init__(self, positions_m, speed_mps: float, rng: np.random.Generator,
                 area: Area = Area()):
        if speed_mps < 0:
            raise ValueError(f"speed must be >= 0 m/s, got {speed_mps}")
        self.positions_m = np.array(positions_m, dtype=float).reshape(-1, 3)
        self.speed_mps = float(speed_mps)
        self.area = area
        self._rng = rng
        self.waypoints_m = area.sample_m(rng, len(self.positions_m))
        self.velocity_mps = np.zeros_like(self.positions_m)
        """ENU velocity of the last step, m/s (zero when static)."""

    @property
    def n(self) -> int:
        return len(self.positions_m)

    def step(self, dt_s: float) -> None:
        """Advance every UAV by ``dt_s`` seconds.

        A UAV that would overshoot its waypoint stops on it and draws the next one; the rest of
        that step is not carried over, which bounds the error by one step's distance.
        """
        if self.speed_mps == 0 or dt_s <= 0:
            self.velocity_mps[:] = 0.0
            return
        start_m = self.positions_m.copy()
        to_go_m = self.waypoints_m - self.positions_m
        distance_m = np.linalg.norm(to_go_m, axis=1)
        travel_m = self.speed_mps * dt_s
        arrived = distance_m <= travel_m
        moving = ~arrived
        scale = travel_m / distance_m[moving]
        self.positions_m[moving] += to_go_m[moving] * scale[:, None]
        self.positions_m[arrived] = self.waypoints_m[arrived]
        if arrived.any():
            self.waypoints_m[arrived] = self.area.sample_m(self._rng, int(arrived.sum()))
        self.velocity_mps = (self.positions_m - start_m) / dt_s
