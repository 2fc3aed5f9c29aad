"""The ``taskqp`` command line."""

from taskqp.cli.main import main

__all__ = ["main"]
