"""Checks of a dataset's raw tables that nuscenes-devkit does not make: their size before the
devkit parses them, what is wrong with one it could not load, and tokens that appear twice.
"""

from __future__ import annotations

import collections
import json
import logging
import os
from collections.abc import Callable, Iterable

from .errors import DatasetError

log = logging.getLogger(__name__)

#: The largest table file, bytes. The largest real one, nuScenes trainval's sample_data.json (2.6 M
#: records), is over 1 GB, and the devkit's JSON parse needs about eleven times a table's size in
#: memory: 4 GiB admits every real table and refuses one that would exhaust any ordinary machine.
#: The environment variable overrides it.
MAX_TABLE_BYTES = 4 * 1024**3
MAX_TABLE_BYTES_ENV = "DOGMFLOW_MAX_TABLE_BYTES"


def max_table_bytes() -> int:
    """``MAX_TABLE_BYTES``, or the value of ``$DOGMFLOW_MAX_TABLE_BYTES``."""
    value = os.environ.get(MAX_TABLE_BYTES_ENV, "")
    try:
        return int(value) if value else MAX_TABLE_BYTES
    except ValueError:
        raise DatasetError(f"{MAX_TABLE_BYTES_ENV} must be a number of bytes, got {value!r}") from None


def check_table_sizes(paths: Iterable[str]) -> None:
    """Refuse a table file past :func:`max_table_bytes` by its size, before anything parses it."""
    limit = max_table_bytes()
    for path in paths:
        size = os.path.getsize(path)
        if size > limit:
            raise DatasetError(
                f"table is {size} bytes, more than the {limit} a table may have (the devkit needs "
                f"about eleven times that in memory; {MAX_TABLE_BYTES_ENV} raises the bound)",
                path=path,
            )


def unreadable_table(table_root: str, tables: Iterable[str]) -> tuple[str, str] | None:
    """(path, reason) of the first table in ``table_root`` that is not a JSON list of records
    with a token each, else None.

    Only called after the devkit failed to load (it names neither table nor reason), so the
    second read of the tables costs nothing on the good path.
    """
    for table in tables:
        path = os.path.join(table_root, f"{table}.json")
        try:
            with open(path) as f:
                records = json.load(f)
        except RecursionError:
            return path, "the JSON is nested too deeply to be a table"
        except ValueError as exc:
            size = os.path.getsize(path)
            return (
                path,
                f"the table is not valid JSON: {exc} ({'empty file' if size == 0 else f'{size} bytes'})",
            )
        except OSError:
            continue  # a missing table is reported by _check_layout before the devkit runs
        if not isinstance(records, list):
            return path, f"the table must be a JSON list of records, not a {type(records).__name__}"
        for k, record in enumerate(records):
            if not isinstance(record, dict) or not isinstance(record.get("token"), str):
                return path, f"record {k} of the table is not an object with a string token"
    return None


def check_unique_tokens(nusc, table_path: Callable[[str], str]) -> None:
    """A token twice in a table: the devkit keeps the last record, silently. Two records that
    differ are a :class:`DatasetError` naming the table and the token; copies, a warning.

    :param nusc: the loaded ``NuScenes``; :param table_path: a table's name -> its file.
    """
    for table in nusc.table_names:
        records = getattr(nusc, table)
        counts = collections.Counter(r["token"] for r in records)
        repeated = {t for t, n in counts.items() if n > 1}
        if not repeated:
            continue
        by_token: dict[str, list[dict]] = collections.defaultdict(list)
        for r in records:
            if r["token"] in repeated:
                by_token[r["token"]].append(r)
        for token, copies in by_token.items():
            # Only the fields every copy has: the devkit's reverse index adds fields to one of them.
            shared = set.intersection(*(set(c) for c in copies))
            if any({k: c[k] for k in shared} != {k: copies[0][k] for k in shared} for c in copies[1:]):
                raise DatasetError(
                    f"token {token} names {len(copies)} different records; a token must be unique",
                    path=table_path(table),
                )
        log.warning(
            "%s: %d tokens appear more than once with the same record (e.g. %s): one copy is used",
            table_path(table),
            len(repeated),
            sorted(repeated)[0],
        )
