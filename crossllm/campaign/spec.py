"""The campaign grid: a cell (configuration x variant x assignment x seed), the spec that lists
the cells in report order and resolves each one's configuration, the command-line pieces of a spec
(`--seeds`, `--variant`), and its file OUT/campaign.spec.json."""

from __future__ import annotations

import collections
import json
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from contracts import keys
from crossllm.campaign.assignments import assign_models, assignment_list, assignment_text
from services.durable import durable_write
from shared.config import MAX_SEED, PRESETS, ConfigError, ExperimentConfig, check_numbers, resolve_config
from shared.exports import render_json

SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
"""Campaign and variant names: safe in a Zenoh key chunk, a run id and a directory name."""


def _check_name(kind: str, name: str) -> None:
    if not isinstance(name, str) or not SAFE_NAME.fullmatch(name):
        raise ValueError(
            f"{kind} name {name!r} is not run-id safe: use 1-64 letters, digits, '_', '-' or '.', "
            "starting with a letter or digit"
        )


@dataclass(frozen=True)
class Cell:
    """One grid cell: a preset, an optional factor variant, an optional LLM-to-start assignment
    and a seed."""

    config: str
    variant: str | None
    seed: int
    assignment: tuple[int, ...] | None = None  # slot i runs the model of roster slot assignment[i]

    @property
    def label(self) -> str:
        """The configuration label: `C4`, `C4-c2.8` for a variant, `C4-a102` for an assignment
        (the `config` in exports)."""
        label = self.config if self.variant is None else f"{self.config}-{self.variant}"
        if self.assignment is not None:
            label += f"-a{assignment_text(self.assignment)}"
        return label

    @property
    def key(self) -> str:
        """`C4-c2.8/s3`: the cell's name in progress lines and reports (its relative run dir)."""
        return f"{self.label}/s{self.seed}"

    def run_id(self, campaign: str) -> str:
        return f"{campaign}-{self.label}-s{self.seed}"

    def rel_dir(self) -> Path:
        return Path(self.label) / f"s{self.seed}"


@dataclass(frozen=True)
class CampaignSpec:
    """configurations x seeds x variants, plus overrides shared by every cell.

    `variants` maps a variant name to its factor overrides, e.g. `{"c2.8": [("ucb_c", 2.8)]}`;
    empty = one plain cell per configuration and seed. With variants, `include_baseline` also runs
    the plain configuration. `overrides` (e.g. `[("rounds", 5)]`) and `file_values` (a config
    file's values) apply to every cell, under the variant's overrides; the seed and the label last.
    """

    name: str
    configs: Sequence[str]
    seeds: Sequence[int]
    variants: Mapping[str, Sequence[tuple[str, Any]]] = field(default_factory=dict)
    include_baseline: bool = False
    overrides: Sequence[tuple[str, Any]] = ()
    file_values: Mapping[str, Any] = field(default_factory=dict)
    assignments: str | int | None = None
    """None: the roster as configured; `"all"`: one cell per permutation of the roster's models
    over its starts; K: the identity plus a seeded sample of K-1 other distinct permutations."""

    def validate(self) -> None:
        _check_name("campaign", self.name)
        if not self.configs:
            raise ValueError("a campaign needs at least one configuration")
        unknown = [c for c in self.configs if c not in PRESETS]
        if unknown:
            raise ValueError(f"unknown configuration(s) {unknown}; presets are {', '.join(PRESETS)}")
        if len(set(self.configs)) != len(self.configs):
            raise ValueError(f"configurations listed twice: {list(self.configs)}")
        if not self.seeds:
            raise ValueError("a campaign needs at least one seed")
        if len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"seeds listed twice: {list(self.seeds)}")
        for config in self.configs:
            _check_name("configuration", config)
        for variant in self.variants:
            _check_name("variant", variant)
        labels = [cell.label for cell in self.cells() if cell.seed == self.seeds[0]]
        if len(set(labels)) != len(labels):
            raise ValueError(f"configuration labels collide: {labels}")
        for cell in self.cells():  # a bad factor (beta=inf, a seed past 2^63 - 1) before any cell runs
            self.resolve(cell)
            keys.check_chunk(cell.run_id(self.name), f"campaign cell {cell.key}: run id")

    def cells(self) -> list[Cell]:
        """The grid in report order: configuration, then variant, then seed."""
        names: list[str | None] = list(self.variants) or [None]
        if self.variants and self.include_baseline:
            names.insert(0, None)
        cells = []
        for c in self.configs:
            for v in names:
                perms: list[tuple[int, ...] | None] = [None]
                if self.assignments is not None:
                    n = len(self._resolve(Cell(c, v, self.seeds[0])).robots)
                    perms = list(assignment_list(n, self.assignments))
                cells += [Cell(c, v, s, a) for a in perms for s in self.seeds]
        return cells

    def _resolve(self, cell: Cell) -> ExperimentConfig:
        layers = [*self.overrides, *(self.variants.get(cell.variant, ()) if cell.variant else ())]
        layers += [("seed", cell.seed), ("config", cell.label)]
        return resolve_config(cell.config, self.file_values, layers, where=f"campaign cell {cell.key}")

    def resolve(self, cell: Cell) -> ExperimentConfig:
        """The cell's full configuration: preset <- file <- overrides <- variant <- seed, label;
        then its assignment moves the models (with their endpoints) over the fixed starts."""
        cfg = self._resolve(cell)
        if cell.assignment is None:
            return cfg
        try:
            return assign_models(cfg, cell.assignment)
        except ValueError as exc:
            raise ConfigError(f"campaign cell {cell.key}: {exc}") from None

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "configs": list(self.configs),
            "seeds": list(self.seeds),
            "variants": {name: [list(kv) for kv in ovr] for name, ovr in self.variants.items()},
            "include_baseline": self.include_baseline,
            "overrides": [list(kv) for kv in self.overrides],
            "file_values": dict(self.file_values),
            "assignments": self.assignments,
        }

    @classmethod
    def from_dict(cls, doc: Any, where: str = "campaign spec") -> CampaignSpec:
        """The inverse of `to_dict` (e.g. a `campaign.spec.json`), checked field by field; the
        grid itself is then checked by `validate`. ValueError names the field and `where`."""

        def bad(key: str, expected: str) -> ValueError:
            got = doc.get(key) if isinstance(doc, dict) else doc
            return ValueError(f"{where}: {key!r} must be {expected}, got {got!r}")

        def pairs(value: Any, key: str) -> list[tuple[str, Any]]:
            if not isinstance(value, list) or not all(
                isinstance(kv, list) and len(kv) == 2 and isinstance(kv[0], str) for kv in value
            ):
                raise bad(key, "a list of [KEY, VALUE] pairs")
            return [(kv[0], kv[1]) for kv in value]

        if not isinstance(doc, dict):
            raise ValueError(f"{where}: expected a JSON object, got {type(doc).__name__}")
        unknown = sorted(set(doc) - SPEC_KEYS)
        if unknown:
            raise ValueError(f"{where}: unknown field(s) {unknown}; a spec has {sorted(SPEC_KEYS)}")
        missing = sorted({"name", "configs", "seeds"} - set(doc))
        if missing:
            raise ValueError(f"{where}: missing field(s) {missing}")
        if not isinstance(doc["name"], str):
            raise bad("name", "a string")
        configs, seeds = doc["configs"], doc["seeds"]
        if not isinstance(configs, list) or not all(isinstance(c, str) for c in configs):
            raise bad("configs", "a list of preset names")
        if not isinstance(seeds, list) or not all(type(s) is int and 0 <= s <= MAX_SEED for s in seeds):
            raise bad("seeds", "a list of integers 0 to 2^63 - 1")
        variants = doc.get("variants", {})
        if not isinstance(variants, dict):
            raise bad("variants", "an object NAME: [[KEY, VALUE], ...]")
        baseline = doc.get("include_baseline", False)
        if not isinstance(baseline, bool):
            raise bad("include_baseline", "true or false")
        file_values = doc.get("file_values", {})
        if not isinstance(file_values, dict):
            raise bad("file_values", "an object")
        assignments = doc.get("assignments")
        if not (
            assignments is None or assignments == "all" or (type(assignments) is int and assignments >= 1)
        ):
            raise bad("assignments", "null, 'all' or a positive count")
        return cls(
            doc["name"],
            configs,
            seeds,
            variants={str(k): pairs(v, f"variants.{k}") for k, v in variants.items()},
            include_baseline=baseline,
            overrides=pairs(doc.get("overrides", []), "overrides"),
            file_values=file_values,
            assignments=assignments,
        )


SPEC_KEYS = frozenset(
    ("name", "configs", "seeds", "variants", "include_baseline", "overrides", "file_values", "assignments")
)


MAX_CAMPAIGN_SEEDS = 10_000
"""More seeds than this is a typo ('0-99999'), not a campaign: refused before a list is built."""


def parse_seeds(text: str) -> list[int]:
    """`"0-4"` -> [0, 1, 2, 3, 4]; `"0,2,5"`; `"3"`; mixed `"0-2,7"`. Non-negative, no repeats."""
    items = [item.strip() for item in text.split(",")]
    if not text.strip() or any(not item for item in items):
        raise ValueError(f"seeds {text!r}: expected e.g. '0-4', '0,2,5' or '3' (an empty item)")
    seeds: list[int] = []
    for item in items:
        lo_text, dash, hi_text = item.partition("-")
        try:
            lo = int(lo_text)
            hi = int(hi_text) if dash else lo
        except ValueError:
            raise ValueError(
                f"seeds {text!r}: {item!r} is not a seed or a range like '0-4' (non-negative integers)"
            ) from None
        if lo < 0 or hi < 0:
            raise ValueError(f"seeds {text!r}: seeds are non-negative, got {item!r}")
        if hi > MAX_SEED:
            raise ValueError(f"seeds {text!r}: a seed is at most 2^63 - 1 ({MAX_SEED}), got {item!r}")
        if hi < lo:
            raise ValueError(f"seeds {text!r}: range {item!r} runs backwards (write '{hi}-{lo}')")
        if len(seeds) + hi - lo + 1 > MAX_CAMPAIGN_SEEDS:
            raise ValueError(f"seeds {text!r}: more than {MAX_CAMPAIGN_SEEDS} seeds")
        seeds.extend(range(lo, hi + 1))
    repeated = sorted(s for s, n in collections.Counter(seeds).items() if n > 1)
    if repeated:
        raise ValueError(f"seeds {text!r}: seed(s) {repeated} listed more than once")
    return seeds


def _split_top_level(text: str) -> list[str]:
    parts, depth, current = [], 0, ""
    for ch in text:
        depth += ch in "[{"
        depth -= ch in "]}"
        if ch == "," and depth == 0:
            parts.append(current)
            current = ""
        else:
            current += ch
    parts.append(current)
    return parts


def parse_variant(text: str) -> tuple[str, list[tuple[str, Any]]]:
    """`"c2.8:ucb_c=2.8"` or `"wide:ucb_c=2.8,beta=0.1"` -> (name, overrides); values as in `--set`."""
    from shared.config import parse_override

    name, sep, body = text.partition(":")
    name = name.strip()
    if not sep or not body.strip():
        raise ValueError(f"variant {text!r}: expected NAME:KEY=VALUE[,KEY=VALUE...] (e.g. c2.8:ucb_c=2.8)")
    _check_name("variant", name)
    try:
        overrides = [parse_override(part.strip()) for part in _split_top_level(body)]
    except ConfigError as exc:
        raise ValueError(f"variant {text!r}: {exc}") from None
    return name, overrides


# ------------------------------------------------------------------------------- campaign.spec.json
#
# The spec travels as OUT/campaign.spec.json (written by every campaign run, every `--cell-index`
# run and `--emit`), so `--collect` needs nothing but the directory (cells.py: cells by index).

SPEC_FILE = "campaign.spec.json"
SPEC_FORMAT = 1


def spec_document(spec: CampaignSpec) -> bytes:
    """campaign.spec.json: the spec and, for a reader's convenience, its cells by index."""
    doc = {
        "format": SPEC_FORMAT,
        "spec": spec.to_dict(),
        "cells": [{"index": i, "key": c.key} for i, c in enumerate(spec.cells())],
    }
    return render_json(doc)


def write_spec(spec: CampaignSpec, out_dir: Path) -> Path:
    """Write OUT/campaign.spec.json atomically (concurrent cells write the same bytes)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / SPEC_FILE
    data = spec_document(spec)
    try:
        if path.read_bytes() == data:
            return path
    except OSError:
        pass
    durable_write(path, data)  # a unique temp name per writer: pods on a shared volume all run as pid 1
    return path


def load_spec(path: Path) -> CampaignSpec:
    """A campaign spec from campaign.spec.json (or a directory holding one); ValueError otherwise."""
    path = Path(path)
    file = path / SPEC_FILE if path.is_dir() else path
    try:
        doc = json.loads(file.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ValueError(
            f"{file} does not exist: every `crossllm campaign` run, `--cell-index` run and `--emit` "
            f"writes {SPEC_FILE} into its out dir"
        ) from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{file}: not a readable campaign spec ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != SPEC_FORMAT or "spec" not in doc:
        raise ValueError(f"{file}: not a campaign spec (expected format {SPEC_FORMAT} with a 'spec' object)")
    spec = CampaignSpec.from_dict(doc["spec"], where=str(file))
    try:
        check_numbers(doc["spec"], "its spec")
        spec.validate()
    except (ConfigError, ValueError) as exc:
        raise ValueError(f"{file}: {exc}") from None
    return spec
