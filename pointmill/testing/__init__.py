"""Test and benchmark scaffolding, not part of the processing product.

- :mod:`pointmill.testing.synthetic`: seeded synthetic scenes (terrain, buildings, trees)
  with known truth, a survey simulator and a LAS/LAZ tile writer; ``pointmill demo`` uses it.
- :mod:`pointmill.testing.copc`: a COPC 1.0 writer (laspy only reads COPC).
"""
