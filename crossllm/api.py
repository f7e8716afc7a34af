"""The Python API: run a configuration, run a campaign, load a run directory as typed results
(docs/python-api.md). `import crossllm` exposes these names lazily, so the command line does not
pay for them.

Every result is read back from the run directory the run wrote, so a run made here, by the
command line, by a campaign cell or on another machine loads the same way: `load(path)`.
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import orjson

from contracts import messages as m
from crossllm.campaign import run as campaign_run
from crossllm.campaign.cells import CampaignResult
from crossllm.campaign.spec import CampaignSpec, load_spec
from crossllm.launch.runs import RunSettings, run_configs
from crossllm.report.build import build_report
from services.llm_writers import roster_writer
from shared.config import ExperimentConfig, preset_names, resolve_config
from shared.llm.advisor import describe_advisor

if TYPE_CHECKING:
    import pandas as pd

__all__ = ["RunResult", "configure", "load", "run", "run_campaign"]

Overrides = Mapping[str, Any] | Sequence[tuple[str, Any]]


def _pairs(overrides: Overrides) -> list[tuple[str, Any]]:
    if isinstance(overrides, Mapping):
        return list(overrides.items())
    return [(str(key), value) for key, value in overrides]


def configure(
    config: str | ExperimentConfig = "C4",
    *,
    seed: int | None = None,
    rounds: int | None = None,
    max_ticks: int | None = None,
    overrides: Overrides = (),
) -> ExperimentConfig:
    """A validated configuration: a preset name (or an ExperimentConfig) with the given factors
    changed (`overrides` as dotted keys, e.g. `{"llm.backend": "rule", "ucb_c": 2.8}`).
    ConfigError names the bad factor."""
    pairs = _pairs(overrides)
    pairs += [
        (k, v) for k, v in (("seed", seed), ("rounds", rounds), ("max_ticks", max_ticks)) if v is not None
    ]
    if isinstance(config, ExperimentConfig):
        values = config.model_dump(mode="json")
        return resolve_config(values.pop("config"), values, pairs, where="crossllm.configure")
    return resolve_config(config, overrides=pairs, where="crossllm.configure")


def run(
    config: str | ExperimentConfig = "C4",
    *,
    seed: int | None = None,
    rounds: int | None = None,
    max_ticks: int | None = None,
    overrides: Overrides = (),
    in_process: bool = True,
    out: str | Path | None = None,
    run_id: str | None = None,
    quiet: bool = True,
) -> RunResult:
    """Run one configuration and load what it wrote. `in_process` runs Algorithm 1 in this process
    (seconds); False runs it as services over Zenoh, as `crossllm run` does. `out` is the run
    directory (a new temporary one when None); the policy writer is the configuration's own
    (`llm.backend`: the stub, an HTTP endpoint, the rule-based advisor, or none)."""
    cfg = configure(config, seed=seed, rounds=rounds, max_ticks=max_ticks, overrides=overrides)
    target = Path(out) if out is not None else Path(tempfile.mkdtemp(prefix=f"crossllm-{cfg.config}-"))
    rid = run_id or f"{cfg.config}-s{cfg.seed}-{time.strftime('%Y%m%d-%H%M%S')}"
    settings = RunSettings(in_process=in_process, quiet=quiet)
    run_configs([cfg], [roster_writer(cfg)], rid, target, settings, echo=lambda line: None)
    return load(target)


def run_campaign(
    spec: CampaignSpec | str | Path | None = None,
    *,
    configs: str | Sequence[str] = "C4",
    seeds: Iterable[int] = range(3),
    overrides: Overrides = (),
    out: str | Path,
    jobs: int = 1,
    in_process: bool = True,
    name: str = "campaign",
) -> CampaignResult:
    """Run (or resume) a campaign into `out` and write campaign.md/json/png. Either a spec (a
    CampaignSpec, or a campaign.spec.json path or directory) or `configs` (preset names, a
    comma-separated list, or `all` / `ablations` / `variants` / `timing`) x `seeds`. `jobs` > 1
    spawns worker processes (guard the calling script with `if __name__ == "__main__":`). Each
    cell's run directory loads with `load(out / cell.rel_dir())`. (`crossllm.campaign` is the
    package that runs campaigns; this is its entry for a script or notebook.)"""
    if spec is None:
        names = preset_names(configs) if isinstance(configs, str) else list(configs)
        spec = CampaignSpec(name, names, list(seeds), overrides=_pairs(overrides))
    elif not isinstance(spec, CampaignSpec):
        spec = load_spec(Path(spec))
    return campaign_run.run_campaign(spec, Path(out), jobs=jobs, distributed=not in_process, progress=False)


def _json(path: Path) -> dict[str, Any]:
    try:
        data = orjson.loads(path.read_bytes())
    except FileNotFoundError:
        raise ValueError(f"{path} does not exist: not a finished run directory") from None
    except orjson.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: the top level is not an object")
    return data


def _bool_columns(model: type[m.Message]) -> list[str]:
    return [name for name, f in model.model_fields.items() if f.annotation is bool]


@dataclass
class RunResult:
    """One run directory, typed: its configuration, summary metrics, advisor and rows. The rows are
    read on first use: `records` (records.csv), `ticks` (ticks.csv), `llm_calls` (llm_calls.jsonl)
    and `evals` (evals.csv, empty without evaluation) as pandas DataFrames, booleans as bool."""

    path: Path
    config: dict[str, Any]
    """config.json: the resolved configuration (roster included) and its provenance."""
    summary: dict[str, Any]
    """The configuration's section 7 metrics (summary.json): success_rate, median, iqr, ..."""
    advisor: str
    """Which policy writer produced the policies, e.g. `rule-based (crossllm rule v1)`."""
    _frames: dict[str, pd.DataFrame] = field(default_factory=dict, repr=False)

    @property
    def label(self) -> str:
        return str(self.config.get("config"))

    def _csv(self, name: str, model: type[m.Message]) -> pd.DataFrame:
        if name not in self._frames:
            import pandas as pd

            path = self.path / name
            if path.is_file():
                frame = pd.read_csv(path, keep_default_na=True)
            else:
                frame = pd.DataFrame(columns=list(model.model_fields))
            for column in _bool_columns(model):
                if column in frame:
                    frame[column] = frame[column].astype(bool)
            self._frames[name] = frame
        return self._frames[name]

    @property
    def records(self) -> pd.DataFrame:
        """One row per robot and round (records.csv)."""
        return self._csv("records.csv", m.RecordRow)

    @property
    def ticks(self) -> pd.DataFrame:
        """One row per robot and tick (ticks.csv)."""
        return self._csv("ticks.csv", m.TickRow)

    @property
    def evals(self) -> pd.DataFrame:
        """Greedy evaluation episodes (evals.csv); no rows when eval_every = 0."""
        return self._csv("evals.csv", m.EvalRow)

    @property
    def llm_calls(self) -> pd.DataFrame:
        """One row per policy-writer call (llm_calls.jsonl): tokens, latency, parse, fallback,
        truncation; no transcripts (llm_transcripts.jsonl has them)."""
        if "llm_calls" not in self._frames:
            import pandas as pd

            lines = (self.path / "llm_calls.jsonl").read_bytes().splitlines()
            rows = [orjson.loads(line) for line in lines if line.strip()]
            self._frames["llm_calls"] = pd.DataFrame.from_records(rows)
        return self._frames["llm_calls"]

    def report(self, out: str | Path | None = None) -> Path:
        """Render the run's report (report.md and its figures) into `out` (default: the run
        directory's `report/`); returns the path of report.md."""
        return build_report([self.path], Path(out) if out is not None else self.path / "report").markdown


def load(run_dir: str | Path) -> RunResult:
    """A finished run directory (of `crossllm run`, `crossllm.run` or a campaign cell) as a
    RunResult. ValueError when it is not one."""
    path = Path(run_dir)
    config = _json(path / "config.json")
    label = config.get("config")
    summaries = _json(path / "summary.json").get("configurations") or {}
    if label not in summaries:
        raise ValueError(f"{path / 'summary.json'} has no metrics of configuration {label!r}")
    return RunResult(path, config, dict(summaries[label]), describe_advisor(config))
