"""Per-particle references: one ray per target particle, no interpolation between rays.

``irs``       the thesis's inward reference scheme (a walk per particle on the kd-tree's neighbours);
``delaunay``  the same walk on the Delaunay neighbour graph (thesis §3.3);
``exact``     the exact line integral from the stellar surface to each particle (method "exact-inward").
"""
