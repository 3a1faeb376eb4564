"""Independent oracles the tests compare edopt against (not part of the package)."""
