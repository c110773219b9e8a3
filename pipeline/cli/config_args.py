"""``--config`` and ``--set`` on every stage command: one way to say which settings a stage runs with.

Precedence: the stage's defaults < ``--config`` (a named config of ``configs/`` or a JSON file) <
the command's own flags < ``--set KEY=VALUE`` (repeatable). ``--config`` takes either the stage's
own settings (e.g. a saved ``config.json``) or a run config (``configs/tiny.json``), whose section
of this stage it reads. ``--set`` keys are the stage's settings, with or without the section
prefix: ``--set n_particles=200000`` or ``--set dogm.n_particles=200000``.
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Callable
from typing import Any

from dogmflow.datasets import settings

from ..run_config import SECTIONS


def add_config_args(p: argparse.ArgumentParser, section: str, what: str) -> None:
    p.add_argument(
        "--config",
        help=f"settings to start from: a {what} JSON, or a run config (configs/: demo, tiny, paper) "
        f"whose '{section}' section is used",
    )
    p.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help=f"override one {what} setting, e.g. --set {section}.seed=3 (JSON values; repeatable)",
    )


def section_of(doc: dict, section: str, where: str = "the config") -> dict:
    """A run config's ``section``, or ``doc`` itself when it is not a run config.

    A document with a section of a run config as a JSON object (``"dogm": {...}``) is a run config:
    a top-level key that is no section then names itself in the error, instead of the stage's
    settings blaming ``description``.
    """
    if any(isinstance(doc.get(s), dict) for s in SECTIONS):
        settings.check_keys(doc, SECTIONS, f"{where} (its sections)")
        return doc.get(section, {})
    return doc


def config_doc(args: argparse.Namespace, section: str) -> tuple[dict, str]:
    """(the ``--config`` settings of ``section``, where they came from)."""
    name = getattr(args, "config", None)
    if not name:
        return {}, f"the {section} defaults"
    return section_of(settings.load_json_config(name), section, f"config {name}"), f"config {name}"


def stage_config(
    args: argparse.Namespace,
    section: str,
    cls: type,
    flags: Callable[[Any], dict] | None = None,
    ignore: tuple[str, ...] = (),
):
    """The flat config dataclass ``cls`` of a stage: defaults < --config < ``flags(cfg)`` < --set."""

    def build(d: dict, where: str):
        return cls.from_dict(d, where) if hasattr(cls, "from_dict") else settings.from_dict(cls, d, where)

    doc, where = config_doc(args, section)
    cfg = build(doc, where)
    d = {k: v for k, v in dataclasses.asdict(cfg).items() if k not in ignore}
    d.update(flags(cfg) if flags else {})
    sets = settings.strip_prefix(settings.parse_sets(getattr(args, "set", None)), section)
    return build(settings.set_nested(d, sets, f"the {section} settings (--set)"), where)
