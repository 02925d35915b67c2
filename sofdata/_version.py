"""The package version, recorded in every product and run (a leaf module: anything may import it)."""

__version__ = "0.1.0"
