"""Small scenes shared by the tests: fast to compile and to jam, but real jams (not mocks)."""

from jamjax.engine import Protocol, System

#: A fast protocol for 64 spheres: a denser start and a controller gain above the (conservative) automatic one.
FAST = Protocol(phi_init=0.3, rate=5e-4, ke_per_mass=1e-14, gain=3e-5, max_steps=60000)
SEED = 1
SMALL = System(n=64, mu=0.2)
