"""Experiments above the physics: the tau scheme comparison (``compare``, ``metrics``) and its figures
(``plots``), the binary-wind study of thesis chapter 4 (``binary``) and the spherical-wind benchmark
(``spherical``)."""
