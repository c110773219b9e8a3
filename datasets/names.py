"""Names from a dataset's own tables that become paths, checked at the boundary.

A scene name becomes a folder of the frames store and a group of the sample store, and a
``filename`` of ``sample_data`` is opened under the dataroot. A table is input: a name such as
``../../x`` or ``/home`` would make a stage write, or read, outside its folder. Every such string
passes through one of these two checks first.
"""

from __future__ import annotations

import os

from .errors import DatasetError

#: A longer name than most file systems take (255 bytes) would fail later, with a worse message.
MAX_NAME_BYTES = 255


def plain_name(name: object, what: str, path: str | None = None, scene: str | None = None) -> str:
    """``name`` if it can be one path component of an output, else a :class:`DatasetError`.

    A plain name is a non-empty string without a path separator, a NUL or another control
    character, is not ``.`` or ``..``, and does not start with ``.`` (the stores' temporary names
    do, and readers skip them).

    :param what: the record it comes from, for the message (e.g. ``"scene record <token>"``).
    :param path: the table it was read from.
    """
    problem = None
    if not isinstance(name, str) or not name:
        problem = "is empty or not a string"
    elif "/" in name or "\\" in name:  # and Windows' separator, where a store may be copied to
        problem = "holds a path separator"
    elif name.startswith("."):
        problem = "starts with '.'"
    elif any(ord(ch) < 32 or ord(ch) == 127 for ch in name):
        problem = "holds a control character"
    elif len(name.encode("utf-8", "surrogateescape")) > MAX_NAME_BYTES:
        problem = f"is longer than {MAX_NAME_BYTES} bytes"
    if problem:
        raise DatasetError(
            f"{what}: the name {name!r} {problem}; a name must be one plain path component",
            path=path,
            scene=scene,
        )
    return name


def path_inside(
    root: str, relative: object, what: str, path: str | None = None, scene: str | None = None
) -> str:
    """``root/relative`` if ``relative`` stays inside ``root``, else a :class:`DatasetError`.

    The test is on the path as written (normalised, not resolved): a dataroot whose ``samples/``
    is a symbolic link to another disk is common and is the user's own choice, while a table's
    absolute path or ``..`` is not.

    :param what: the record that holds the path (e.g. ``"sample_data <token> filename"``).
    """
    if not isinstance(relative, str) or not relative:
        raise DatasetError(f"{what} is empty or not a string", path=path, scene=scene)
    normal = os.path.normpath(relative)
    if os.path.isabs(relative) or normal == ".." or normal.startswith(".." + os.sep) or "\0" in relative:
        raise DatasetError(
            f"{what} {relative!r} points outside the dataroot; it must be a path under it",
            path=path,
            scene=scene,
        )
    return os.path.join(root, relative)
