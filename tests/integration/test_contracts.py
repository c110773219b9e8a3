"""One owner per contract: a sample's time axis and channels, and the keyframe file's arrays, are
defined in one module each and imported everywhere else.

The source is read with ``ast``: a second assignment to an owned name anywhere in the sources or
the tests fails, and so does a literal that restates an owned value (a hard-coded channel tuple or offset
list) in the packages, ``bench/`` or ``docs/results/`` scripts, and a config field whose default
restates a count as a number. Tests may spell values out: they check the owner.
"""

from __future__ import annotations

import ast
from pathlib import Path

from helpers import REPO_ROOT

from dogmflow.datasets import frames_store, shards

#: name -> the module (path from the repository root) that alone defines it.
OWNERS = {
    "N_PAST": "datasets/shards.py",
    "N_FUTURE": "datasets/shards.py",
    "STEP_S": "datasets/shards.py",
    "PAST_S": "datasets/shards.py",
    "FUTURE_S": "datasets/shards.py",
    "INPUT_CHANNELS": "datasets/shards.py",
    "OGM_CHANNELS": "datasets/shards.py",
    "KEYFRAME_ARRAYS": "datasets/frames_store.py",
}
#: Where a restated value counts as a second definition.
SOURCE_FOLDERS = ("datasets", "dogm_filter", "lss_seg", "model", "pipeline", "bench", "docs/results")
#: Config fields that carry a count or the step of the time axis: their defaults import the owner.
COUNT_FIELDS = {"n_past", "n_future", "in_channels", "dt_s"}


def _python_files(folders: tuple[str, ...] = (*SOURCE_FOLDERS, "tests")) -> list[Path]:
    """The repository's own Python files (not a build's copies of them)."""
    return sorted(p for f in folders for p in (REPO_ROOT / f).rglob("*.py") if "__pycache__" not in p.parts)


def _assigned_names(tree: ast.AST) -> list[tuple[str, int]]:
    """(name, line) of every name bound by an assignment at any depth (tuple targets unpacked)."""
    out = []

    def targets(node: ast.AST) -> None:
        if isinstance(node, ast.Name):
            out.append((node.id, node.lineno))
        elif isinstance(node, ast.Tuple | ast.List):
            for elt in node.elts:
                targets(elt)
        elif isinstance(node, ast.Starred):
            targets(node.value)

    for node in ast.walk(tree):
        if isinstance(node, ast.Assign):
            for t in node.targets:
                targets(t)
        elif isinstance(node, ast.AnnAssign | ast.AugAssign | ast.NamedExpr):
            targets(node.target)
    return out


def test_each_owned_name_is_defined_in_its_owner_alone() -> None:
    files = _python_files()
    scanned = {p.relative_to(REPO_ROOT).as_posix() for p in files}
    for folder in (*SOURCE_FOLDERS[:6], "tests"):  # the packages, bench/ and the tests
        assert any(rel.startswith(folder + "/") for rel in scanned), f"no {folder}/ file scanned"
    assert "tests/integration/test_contracts.py" in scanned  # the test folders at any depth
    found, in_owner = [], set()
    for path in files:
        rel = path.relative_to(REPO_ROOT).as_posix()
        for name, line in _assigned_names(ast.parse(path.read_text())):
            if name in OWNERS and OWNERS[name] == rel:
                in_owner.add(name)
            elif name in OWNERS:
                found.append(f"{rel}:{line} defines {name} (owner: {OWNERS[name]})")
    assert in_owner == set(OWNERS), "the scan must see each owner's own definition"
    assert found == []


def _literal(node: ast.AST):
    try:
        value = ast.literal_eval(node)
    except (ValueError, SyntaxError, TypeError):
        return None
    return tuple(value) if isinstance(value, list | tuple) else None


def test_no_module_restates_an_owned_value_as_a_literal() -> None:
    values = {
        "INPUT_CHANNELS": shards.INPUT_CHANNELS,
        "OGM_CHANNELS": shards.OGM_CHANNELS,
        "PAST_S": shards.PAST_S,
        "FUTURE_S": shards.FUTURE_S,
        "KEYFRAME_ARRAYS": frames_store.KEYFRAME_ARRAYS,
    }
    found, in_owner = [], set()
    for path in _python_files(SOURCE_FOLDERS):
        rel = path.relative_to(REPO_ROOT).as_posix()
        for node in ast.walk(ast.parse(path.read_text())):
            if not isinstance(node, ast.Tuple | ast.List):
                continue
            literal = _literal(node)
            for name, value in values.items():
                if literal == tuple(value) and OWNERS[name] == rel:
                    in_owner.add(name)
                elif literal == tuple(value):
                    found.append(f"{rel}:{node.lineno} restates {name} {value}")
    # the channel and array tuples are spelt out in their owners: the scan must match them there
    assert in_owner >= {"INPUT_CHANNELS", "OGM_CHANNELS", "KEYFRAME_ARRAYS"}, in_owner
    assert found == []


def test_config_fields_take_their_counts_from_the_owner() -> None:
    found, declared = [], set()
    for path in _python_files(SOURCE_FOLDERS):
        rel = path.relative_to(REPO_ROOT).as_posix()
        for node in ast.walk(ast.parse(path.read_text())):
            if (
                isinstance(node, ast.AnnAssign)
                and isinstance(node.target, ast.Name)
                and node.target.id in COUNT_FIELDS
                and node.value is not None
            ):
                declared.add(node.target.id)
                if isinstance(node.value, ast.Constant):
                    found.append(f"{rel}:{node.lineno} {node.target.id} = {node.value.value!r}")
    assert declared == COUNT_FIELDS, "the scan must see every such field's default"
    assert found == []


def test_the_owned_values_agree_with_each_other() -> None:
    assert len(shards.PAST_S) == shards.N_PAST and len(shards.FUTURE_S) == shards.N_FUTURE
    assert shards.PAST_S[-1] == 0.0 and shards.FUTURE_S[0] == shards.STEP_S
    assert set(shards.OGM_CHANNELS) <= set(shards.INPUT_CHANNELS)
    specs = shards.array_specs()
    assert specs["inputs"][0][:2] == (shards.N_PAST, len(shards.INPUT_CHANNELS))
    assert specs["fut_ogm"][0][:2] == (shards.N_FUTURE, len(shards.OGM_CHANNELS))


def test_a_keyframe_file_holds_exactly_the_keyframe_arrays_in_their_order(tmp_path: Path) -> None:
    import zipfile

    import numpy as np
    import pytest

    rng = np.random.default_rng(0)
    arrays = {name: rng.integers(0, 2, (8, 8)).astype(np.uint8) for name in frames_store.KEYFRAME_ARRAYS}
    arrays["P"] = rng.random((4, 8, 8)).astype(np.float16)
    path = tmp_path / "kf_000.npz"
    frames_store.write_keyframe(str(path), dict(reversed(arrays.items())))  # any order in, one order out
    members = zipfile.ZipFile(path).infolist()
    assert [m.filename for m in members] == [f"{n}.npy" for n in frames_store.KEYFRAME_ARRAYS]
    assert {m.compress_type for m in members} == {zipfile.ZIP_DEFLATED}
    back = frames_store.read_keyframe(str(path))
    assert list(back) == list(frames_store.KEYFRAME_ARRAYS)
    assert all(np.array_equal(back[n], arrays[n]) and back[n].dtype == arrays[n].dtype for n in arrays)
    with pytest.raises(ValueError, match="a keyframe file holds"):
        frames_store.write_keyframe(str(tmp_path / "kf_001.npz"), {"P": arrays["P"]})
