"""Logistic growth of the triangles' rest areas (spec: eq. (5), exact solution per step)."""

import warp as wp


@wp.func
def logistic_area(area: float, growth_rate: float, carrying_capacity: float, dt: float):
    """A <- k / (1 + (k / A - 1) exp(-m dt))  [mm^2]; m [1 / time], k [mm^2]."""
    return carrying_capacity / (1.0 + (carrying_capacity / area - 1.0) * wp.exp(-growth_rate * dt))
