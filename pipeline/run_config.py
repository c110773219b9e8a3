"""The settings of a whole run (``dogmflow run``, ``dogmflow demo``): one JSON file, a section per stage.

    {"dogm": {DogmConfig keys}, "frames": {workers, backend, address},
     "lss": {LssConfig keys}, "lss_infer": {threads},
     "shards": {flow, cells, cell_m, workers, backend, address},
     "model": {ForecastConfig, nested: network / loss / train / ...},
     "networks": {run name: ForecastConfig keys over "model", e.g. {"arch": "prednet", ...}},
     "evaluate": {samples, batch_size, max_batches, threads, figures},
     "description": "free text"}

A section left out takes its stage's defaults; an unknown key anywhere is an error naming it. The
named configs live in ``configs/`` (``paper``, ``demo``, ``tiny``). ``--set section.key=value``
overrides any key (``--set dogm.n_particles=200000``, ``--set model.train.lr=1e-3``,
``--set networks.prednet.train.max_steps=5``). The resolved config is saved as ``OUT/run_config.json``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

from dogmflow.datasets import settings
from dogmflow.datasets.grid import GridSpec
from dogmflow.dogm_filter.config import DogmConfig
from dogmflow.lss_seg.config import LssConfig
from dogmflow.model.config import ForecastConfig


@dataclass(frozen=True)
class WorkerSettings:
    workers: int = 2  # worker processes (one scene each)
    backend: str = "local"  # 'local' processes or 'ray' tasks
    address: str | None = None  # Ray cluster address ('auto', HOST:PORT; None: a local instance)


@dataclass(frozen=True)
class ShardsSettings(WorkerSettings):
    flow: str = "centroid"  # backward flow of the boxes: 'centroid' (paper) or 'rigid'
    cells: int = 240  # sample grid side, cells (paper: 240 x 240)
    cell_m: float = 0.25  # its cell edge, m (paper: 0.25, i.e. 60 m; the CPU preset: 120 x 0.5 m)

    @property
    def grid(self) -> GridSpec:
        """The sample grid, centred on ego(t) as every sample grid."""
        return GridSpec(self.cells, self.cells, self.cell_m)


@dataclass(frozen=True)
class InferSettings:
    threads: int = 1  # torch threads of infer-lss


@dataclass(frozen=True)
class EvaluateSettings:
    samples: int = 0  # K >= 2: score the diversity of K sampled futures (0: none)
    batch_size: int = 2
    max_batches: int | None = None  # None: the whole split
    threads: int | None = None  # torch CPU threads (None: torch's default)
    figures: bool = True  # draw the paper's figures


SECTIONS = ("description", "dogm", "frames", "lss", "lss_infer", "shards", "model", "networks", "evaluate")


def _merge(base: dict, over: dict) -> dict:
    """Nested dicts: ``over``'s values win, section by section."""
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


@dataclass(frozen=True)
class RunConfig:
    dogm: DogmConfig = field(default_factory=DogmConfig)
    frames: WorkerSettings = field(default_factory=WorkerSettings)
    lss: LssConfig = field(default_factory=LssConfig)
    lss_infer: InferSettings = field(default_factory=InferSettings)
    shards: ShardsSettings = field(default_factory=ShardsSettings)
    model: ForecastConfig = field(default_factory=ForecastConfig)
    networks: dict[str, ForecastConfig] = field(default_factory=lambda: {"dogmflow": ForecastConfig()})
    evaluate: EvaluateSettings = field(default_factory=EvaluateSettings)
    description: str = ""

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str = "the run config") -> RunConfig:
        settings.check_keys(d, SECTIONS, where)
        model_doc = d.get("model", {})
        model = ForecastConfig.from_dict(model_doc, f"section 'model' of {where}")
        nets = d.get("networks", {"dogmflow": {}})
        if not isinstance(nets, dict) or not nets:
            raise settings.ConfigError(f"section 'networks' of {where} must name at least one network")
        return cls(
            dogm=DogmConfig.from_dict(d.get("dogm", {}), f"section 'dogm' of {where}"),
            frames=settings.from_dict(WorkerSettings, d.get("frames", {}), f"section 'frames' of {where}"),
            lss=LssConfig.from_dict(d.get("lss", {}), f"section 'lss' of {where}"),
            lss_infer=settings.from_dict(
                InferSettings, d.get("lss_infer", {}), f"section 'lss_infer' of {where}"
            ),
            shards=settings.from_dict(ShardsSettings, d.get("shards", {}), f"section 'shards' of {where}"),
            model=model,
            networks={
                name: ForecastConfig.from_dict(
                    _merge(model.to_dict(), over), f"network {name!r} (section 'networks') of {where}"
                )
                for name, over in nets.items()
            },
            evaluate=settings.from_dict(
                EvaluateSettings, d.get("evaluate", {}), f"section 'evaluate' of {where}"
            ),
            description=str(d.get("description", "")),
        )

    @classmethod
    def load(cls, name_or_path: str | None, overrides: dict[str, Any] | None = None) -> RunConfig:
        """A named config or JSON file (None: every default), then ``--set`` overrides."""
        doc = settings.load_json_config(name_or_path) if name_or_path else {}
        where = f"config {name_or_path}" if name_or_path else "the default run config"
        if overrides:
            doc = settings.set_nested(
                cls.from_dict(doc, where).to_source(doc),
                overrides,
                where + " (--set)",
                open_sections=("networks", "model.baseline"),
            )
        return cls.from_dict(doc, where)

    def to_source(self, doc: dict) -> dict:
        """The full nested dict of every section (defaults filled), keeping ``networks`` as written:
        what ``--set`` keys are checked against."""
        full = self.to_dict()
        full["networks"] = dict(doc.get("networks", {"dogmflow": {}}))
        return full

    def to_dict(self) -> dict[str, Any]:
        """The resolved config (every key, networks in full): what a run saves."""
        lss = self.lss.to_dict()
        lss.pop("bev_grid")
        return {
            "description": self.description,
            "dogm": self.dogm.to_dict(),
            "frames": asdict(self.frames),
            "lss": lss,
            "lss_infer": asdict(self.lss_infer),
            "shards": asdict(self.shards),
            "model": self.model.to_dict(),
            "networks": {name: cfg.to_dict() for name, cfg in self.networks.items()},
            "evaluate": asdict(self.evaluate),
        }
