"""mavroute: attack-resilient Sarsa(lambda) routing for MAVLink UAV swarms.

The method is that of He, Jia et al., "Routing Recovery for UAV Networks with Deliberate
Attacks: A Reinforcement Learning based Approach", IEEE GLOBECOM 2023.
"""

__version__ = "0.1.0"
