"""The one error type of the datasets layer: it always says which file or record, and which scene."""

from __future__ import annotations


class DatasetError(Exception):
    """Bad or missing input. Carries the offending path/record and scene for the caller's report.

    :param message: what is wrong, in words a user can act on.
    :param path: the file or table record at fault, if any.
    :param scene: the scene it belongs to, if known.
    """

    def __init__(self, message: str, path: str | None = None, scene: str | None = None) -> None:
        self.path = path
        self.scene = scene
        where = []
        if scene:
            where.append(f"scene {scene!r}")
        if path:
            where.append(f"{path}")
        super().__init__(f"{': '.join(where)}: {message}" if where else message)
