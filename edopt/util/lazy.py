"""Lazy re-exports (PEP 562), so that ``import edopt`` or ``edopt --help`` does not import
cvxpy, scipy.sparse.linalg or matplotlib until a name that needs them is used."""
import importlib

__all__ = ["lazy_exports"]


def lazy_exports(package: str, table: dict[str, str]):
    """``__getattr__`` and ``__dir__`` for a package whose public names live in submodules.

    Parameters
    ----------
    package : str
        The package's ``__name__``.
    table : dict
        Public name → submodule path relative to the package (``"model.io"``).
    """
    def __getattr__(name: str):
        try:
            mod = table[name]
        except KeyError:
            raise AttributeError(f"module {package!r} has no attribute {name!r}") from None
        value = getattr(importlib.import_module(f"{package}.{mod}"), name)
        globals_ = importlib.import_module(package).__dict__
        globals_[name] = value  # cached: the next access is a plain attribute
        return value

    def __dir__():
        return sorted(set(table) | set(importlib.import_module(package).__dict__))

    return __getattr__, __dir__
