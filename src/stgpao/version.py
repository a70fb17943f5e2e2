"""The stgpao version: one string, imported by the package face, the result files and the CLI.

A leaf module (it imports nothing), so reading the version never loads the package.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
