"""Deterministic simulation of a whole deployment: the role nodes over an in-memory bus and a virtual
clock (:mod:`mtd.dst.bus`), seeded network and process faults (:mod:`mtd.dst.faults`) and a checker
of the recorded history (:mod:`mtd.dst.check`). docs/faults.md "Deterministic simulation"."""
