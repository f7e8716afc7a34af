"""Campaigns: configurations x seeds (x factor variants), each cell an independent experiment.

Every cell has its own run id (`<campaign>-<label>-s<seed>`, `<label>` = `<config>[-<variant>]`)
and its own run directory `OUT/<label>/s<seed>/` with the usual exports (SPEC section 9). Cells run
`jobs` at a time in worker processes: in-process experiments, or distributed ones (each worker
drives `launch_distributed`, all sharing one Zenoh router that the campaign starts if none listens).

A cell is written into `s<seed>.partial/` and renamed to `s<seed>/` only once complete, so an
interrupted or failed campaign never leaves a half-written directory that looks finished. Rerunning
the same campaign skips every cell whose directory holds a complete run of the same resolved
configuration (summary.json with N*K records, the same config.json, keys added by a later version
counted at their defaults) and reruns the others from scratch. The campaign ends with
`OUT/campaign.json`, `OUT/campaign.md` and `OUT/campaign_ci.png`: per-seed results and the
across-seed mean with a 95 % bootstrap interval (`shared.metrics.aggregate`), the statistics of
today's standard (IQM and mean with stratified-bootstrap CIs over runs, performance profiles, the
probability of improvement of every pair: `shared.metrics.campaign_stats`, issue #23) in
`campaign_stats.png`, the comparison with the paper, `campaign_records.csv/.parquet` (every cell's
records, long format) and `marl_eval.json` (marl-eval's raw-data format).

With `assignments` (`--assignments all|K`, issue #11 item 5) every configuration also runs one cell
per LLM-to-start assignment (label `<config>-a<perm>`, e.g. `C4-a102`), and the reports add a model x
start table (mean completion ticks and success rate per model on each start, with bootstrap CIs).

Past one machine (issue #12 item 4): a cell is a pure, idempotent function of its index
(`run_cell_index`), so cells can run on Ray (`executor="ray"`, `executors.run_ray`), as a Kubernetes
Indexed Job (`k8s.py`) or one by one anywhere; every run writes OUT/campaign.spec.json and
`collect_campaign` builds the reports from whatever cells OUT holds, listing the missing ones.

The modules, each importing only those above it:

    assignments.py  LLM-to-start permutations: `--assignments`, the permuted roster
    spec.py         `Cell`, `CampaignSpec` (the grid), `--seeds` / `--variant`, campaign.spec.json
    cells.py        one cell's run: `run_cell`, the complete-run check, `run_cell_index`, `CampaignResult`
    statistics.py   the statistics block and its files: campaign_stats.png, records table, marl_eval.json
    reports.py      campaign.json / campaign.md / campaign_ci.png from a `CampaignResult`
    executors.py    where pending cells run: in this process, a spawned pool, or Ray; the progress
                    (a bar on a terminal, plain lines elsewhere, an ETA from measured cell times)
    run.py          `run_campaign` (run or resume, then report) and `collect_campaign` (report only)
    k8s.py          `--emit k8s-job`: the campaign as a Kubernetes Indexed Job (uses spec.py only)
"""

from crossllm.campaign.assignments import parse_assignments
from crossllm.campaign.cells import FINISHED, run_cell_index
from crossllm.campaign.executors import ExecutorUnavailable, check_executor
from crossllm.campaign.k8s import k8s_job_yaml
from crossllm.campaign.run import collect_campaign, run_campaign
from crossllm.campaign.spec import CampaignSpec, load_spec, parse_seeds, parse_variant

__all__ = [
    "FINISHED",
    "CampaignSpec",
    "ExecutorUnavailable",
    "check_executor",
    "collect_campaign",
    "k8s_job_yaml",
    "load_spec",
    "parse_assignments",
    "parse_seeds",
    "parse_variant",
    "run_campaign",
    "run_cell_index",
]
