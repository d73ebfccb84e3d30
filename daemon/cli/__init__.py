"""The ``reflexd`` command line: its commands, argument parsers and figures."""

from reflexd.daemon.cli.commands import main

__all__ = ["main"]
