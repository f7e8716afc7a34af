"""`crossllm campaign`: configurations x seeds (x variants) as independent runs (crossllm/campaign)."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from crossllm.cli.options import (
    ENDPOINT_ENV,
    config_file_option,
    config_option,
    endpoint_callback,
    fail,
    out_dir_callback,
    set_option,
)
from crossllm.launch import PRIVATE_ENDPOINT, RunDirBusy
from shared.config import ConfigError, load_config_file, parse_override, preset_names


@click.command("campaign")
@click.option("--config", "config", default="all", show_default=True,
              help="Presets: a comma list, 'all' (C1-C4), 'ablations', 'variants' or 'timing'.")  # fmt: skip
@click.option("--seeds", default="0-4", show_default=True, help="Seeds: '0-4', '0,2,5' or '3'.")
@click.option("--variant", "variants", multiple=True, metavar="NAME:KEY=V[,KEY=V]",
              help="A factor-override variant of every configuration, e.g. c2.8:ucb_c=2.8.")  # fmt: skip
@config_option("--rounds", type=click.IntRange(min=1))
@config_option("--max-ticks", type=click.IntRange(min=1))
@click.option("--assignments", default=None, metavar="all|K",
              help="LLM-to-start assignments: every permutation of the models over the starts ('all'),"
                   " or the identity plus K-1 seeded others.")  # fmt: skip
@click.option("--name", default="campaign", show_default=True, help="Campaign name (prefix of every run id).")
@click.option("--spec", "spec_file", type=click.Path(path_type=Path, dir_okay=False, exists=True),
              help="The grid from a campaign.spec.json (replaces --config, --seeds, ...).")  # fmt: skip
@click.option("--out", type=click.Path(path_type=Path, file_okay=False), callback=out_dir_callback,
              help="Campaign directory (not with --collect; --emit: the out dir in the pods).")  # fmt: skip
@click.option("--jobs", type=click.IntRange(min=1), default=None,
              help="Experiments at once [cores; a Ray cluster: its CPUs; --emit: parallelism].")  # fmt: skip
@click.option(
    "--in-process", is_flag=True, help="Each experiment in one process instead of services over Zenoh."
)
@click.option(
    "--endpoint", envvar=ENDPOINT_ENV, default=PRIVATE_ENDPOINT, show_default=True,
    callback=endpoint_callback,
    help=f"Zenoh router of the campaign's runs: by default its own on a free port; a fixed port joins a"
    f" router that listens there [{ENDPOINT_ENV}].",
)  # fmt: skip
@click.option("--executor", type=click.Choice(["local", "ray"]), default="local", show_default=True,
              help="Where cells run: local processes, or Ray tasks (RAY_ADDRESS: a cluster).")  # fmt: skip
@click.option("--cell-index", type=click.IntRange(min=0), default=None,
              help="Run only cell INDEX of the grid (idempotent, no report): a Job pod.")  # fmt: skip
@click.option("--collect", "collect_dir", type=click.Path(path_type=Path, file_okay=False, exists=True),
              help="Build the report from the cells already in DIR (any executor); run nothing.")  # fmt: skip
@click.option("--emit", type=click.Choice(["k8s-job"]), default=None,
              help="Write a Kubernetes Indexed Job (a pod per cell); run nothing.")  # fmt: skip
@click.option("--emit-out", default="-", show_default=True, metavar="FILE|-", help="Where --emit writes.")
@click.option("--pvc", default="crossllm-results", show_default=True,
              help="--emit: the PersistentVolumeClaim mounted at --out in every pod.")  # fmt: skip
@click.option("--image", default="crossllm:latest", show_default=True, help="--emit: the container image.")
@click.option("--namespace", default="crossllm", show_default=True, help="--emit: the Job's namespace.")
@click.option("--backoff-per-index", type=click.IntRange(min=0), default=2, show_default=True,
              help="--emit: retries of a failed cell (backoffLimitPerIndex).")  # fmt: skip
@config_file_option
@set_option
@click.option("--quiet", "-q", is_flag=True, help="No progress bar.")
def campaign_cmd(
    config: str,
    seeds: str,
    variants: tuple[str, ...],
    rounds: int | None,
    max_ticks: int | None,
    assignments: str | None,
    name: str,
    spec_file: Path | None,
    out: Path | None,
    jobs: int | None,
    in_process: bool,
    endpoint: str,
    executor: str,
    cell_index: int | None,
    collect_dir: Path | None,
    emit: str | None,
    emit_out: str,
    pvc: str,
    image: str,
    namespace: str,
    backoff_per_index: int,
    config_file: Path | None,
    sets: tuple[str, ...],
    quiet: bool,
) -> None:
    """Configurations x seeds (x variants) as independent runs, resumable, with 95 % bootstrap CIs.

    Cells run on local worker processes or Ray (--executor), one by index (--cell-index), or as a
    Kubernetes Indexed Job (--emit k8s-job); --collect DIR reports on whatever cells DIR holds."""
    from crossllm import campaign as camp

    modes = [flag for flag, on in (("--cell-index", cell_index is not None), ("--collect", collect_dir),
                                   ("--emit", emit)) if on]  # fmt: skip
    if len(modes) > 1:
        fail(f"{' and '.join(modes)} cannot be combined")
    if collect_dir is not None:
        try:
            collected = camp.collect_campaign(collect_dir)
        except (ConfigError, ValueError) as exc:
            fail(str(exc))
        missing = collected.count("missing")
        failed = collected.count("failed")
        files = ", ".join(str(p) for p in collected.files.values())
        click.echo(f"Campaign: {files} ({collected.count('done')} done, {missing} missing, {failed} failed)")
        sys.exit(0 if collected.ok else 1)
    if out is None:
        fail("--out is required (the campaign directory), except with --collect")
    grid = {"config", "seeds", "variants", "rounds", "max_ticks", "assignments", "name", "config_file"}
    grid |= {"sets"}  # the flags a --spec replaces
    ctx = click.get_current_context()
    given = [param.opts[0] for param in ctx.command.params if param.name in grid
             and ctx.get_parameter_source(param.name) is not click.core.ParameterSource.DEFAULT]  # fmt: skip
    if spec_file is not None and given:
        fail(f"--spec {spec_file} defines the grid: drop {', '.join(given)}")
    try:
        if spec_file is not None:
            spec = camp.load_spec(spec_file)
        else:
            overrides = [parse_override(item) for item in sets]
            overrides += [(k, v) for k, v in (("rounds", rounds), ("max_ticks", max_ticks)) if v is not None]
            spec = camp.CampaignSpec(
                name,
                preset_names(config),
                camp.parse_seeds(seeds),
                variants=dict(camp.parse_variant(v) for v in variants),
                overrides=overrides,
                file_values=load_config_file(config_file) if config_file else {},
                assignments=camp.parse_assignments(assignments) if assignments is not None else None,
            )
        spec.validate()
        if emit is not None:
            from crossllm.campaign import k8s_job_yaml

            text = k8s_job_yaml(spec, out.as_posix(), parallelism=jobs or 1, pvc=pvc, image=image,
                                namespace=namespace, in_process=in_process,
                                backoff_per_index=backoff_per_index)  # fmt: skip
        elif cell_index is None:
            camp.check_executor(executor)
    except (ConfigError, ValueError, camp.ExecutorUnavailable) as exc:
        fail(str(exc))
    if emit is not None:
        if emit_out == "-":
            click.echo(text, nl=False)
        else:
            try:
                Path(emit_out).write_text(text, encoding="utf-8")
            except OSError as exc:
                fail(f"--emit-out {emit_out}: {exc}")
            click.echo(f"Kubernetes Job: {emit_out} ({len(spec.cells())} cells)", err=True)
        return
    if cell_index is not None:
        try:
            cell = camp.run_cell_index(spec, out, cell_index, distributed=not in_process, endpoint=endpoint)
        except (ConfigError, ValueError) as exc:  # RunDirBusy included
            fail(str(exc))
        except KeyboardInterrupt:
            sys.exit(130)
        error = f": {cell.outcome.error}" if cell.outcome.error else ""
        click.echo(f"cell {cell_index} {cell.cell.key}: {cell.status}{error} ({cell.run_dir})")
        sys.exit(0 if cell.status in camp.FINISHED else 1)
    try:
        distributed = not in_process
        result = camp.run_campaign(
            spec, out, jobs, distributed=distributed, endpoint=endpoint, progress=not quiet, executor=executor
        )
    except (camp.ExecutorUnavailable, RunDirBusy) as exc:
        fail(str(exc))
    except KeyboardInterrupt:
        click.echo(
            "crossllm: campaign interrupted; finished runs are kept, rerun the same command to resume",
            err=True,
        )
        sys.exit(130)
    click.echo(f"Campaign: {', '.join(str(p) for p in result.files.values())} ({len(result.failed)} failed)")
    sys.exit(0 if result.ok else 1)
