"""Role nodes without I/O: plant, sensor host, fusion, scheduler, attacker (docs/services.md).

Each node holds named state and answers ``on_message(msg, now)`` and ``due(now)`` with a list of
:mod:`mtd.nodes.actions`; a runtime executes them over Zenoh (``services.runtime``) or in memory
(``mtd.dst``). Nothing here imports Zenoh, reads a clock or touches a file.
"""
