"""The command line: one command table, parse, call the API, print."""
from .commands import main

__all__ = ["main"]
