"""The base class of the errors the library raises for bad input or a failed precondition.

Each module's error (`MeshError`, `ConfigError`, `DatasetError`, `SceneError`, …) derives from
`VacgraspError` and from the built-in error it has always been (`ValueError` for bad input), so
`except ValueError` keeps working and a caller that reports errors (the command line) catches one
class. Their messages are one line that names the input and the problem.
"""

from __future__ import annotations

__all__ = ["VacgraspError"]


class VacgraspError(Exception):
    """Bad input or a failed precondition, said in one line."""
