"""apc: a design file -> certified tube-MPC sets -> three parametric QPs -> embedded C.

The stages, in the order they run (docs/architecture.md): :mod:`.design`, :mod:`.qp`,
:mod:`.pipeline`, :mod:`.emit`, :mod:`.sim`, :mod:`.plots`, :mod:`.bench`, :mod:`.scale`, and
the command line :mod:`.cli` above them.
"""
