"""The verdict of a sweep row: one definition for the sweep's files and its report (a light
module: the CLI's help imports the sweep's executors, which must not pull the renderer)."""

__all__ = ["verdict"]


def verdict(r) -> str:
    """``passed``, ``failed`` or ``error`` for a sweep row."""
    if r.get("error"):
        return "error"
    return "passed" if r.get("passed") else "failed"
