"""The ``mtd`` command, above every other package.

The library ``mtd`` is imported by ``services``, ``deploy`` and ``bench``; the command uses all of them
(``mtd deploy``, ``mtd bench``, ``mtd report --serve``), so it lives here and ``mtd`` imports none of
its users (tests/unit/test_layers.py checks that).
"""

from cli.main import build_parser, main

__all__ = ["build_parser", "main"]
