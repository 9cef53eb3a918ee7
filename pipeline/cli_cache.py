"""``siamdepth cache ls | du | verify | gc | clear``: look into the cache, check it, prune it (registered in
``pipeline.cli``; the work is ``pipeline.io.cache_admin``)."""
from __future__ import annotations

import sys

import click

from pipeline.cli_options import command_cache
from pipeline.errors import SiamdepthError

STAGE = click.option("--stage", default=None, help="Only the entries of this stage (ingest, dataset, train, ...).")


@click.group(name="cache")
def cache_group() -> None:
    """Inspect, check and prune the cache root (--cache-dir, $SIAMDEPTH_CACHE or ./cache).

    \b
    Examples:
      siamdepth cache ls --stage train
      siamdepth cache du
      siamdepth cache verify --fix            # re-hash every file; move damaged entries aside
      siamdepth cache gc --keep-latest --dry-run
      siamdepth cache clear                   # the whole cache root (make clean)
    """


@cache_group.command("ls")
@STAGE
def ls(stage: str | None) -> None:
    """Entries: stage, key, size, created, the machine they were made on, and what depends on them."""
    # lazy: a command imports what it runs only when it runs, so `siamdepth --help` and the others start quicker
    from pipeline.io import cache_admin as ca

    everything = ca.entries(command_cache().root)
    used_by = ca.dependents(everything)
    latest = {k: p for p, k in ca.latest_keys(command_cache().root).items()}
    shown = [e for e in everything if stage is None or e.stage == stage]
    click.echo(f"{'stage':<10} {'key':<20} {'size':>10}  {'created':<19}  {'made on':<28} used by")
    for e in shown:
        users = used_by.get(e.key, [])
        note = ", ".join(users[:3]) + (f" (+{len(users) - 3})" if len(users) > 3 else "") or "-"
        if e.key in latest:
            note += f"  [{latest[e.key]}]"
        click.echo(f"{e.stage:<10} {e.key:<20} {ca.human(e.size):>10}  {e.created:<19}  {e.host[:28]:<28} {note}")
    click.echo(f"{len(shown)} entries, {ca.human(sum(e.size for e in shown))}")


@cache_group.command("du")
def du() -> None:
    """Size per stage and in all."""
    # lazy: a command imports what it runs only when it runs, so `siamdepth --help` and the others start quicker
    from pipeline.io import cache_admin as ca

    per: dict[str, list[int]] = {}
    for e in ca.entries(command_cache().root):
        per.setdefault(e.stage, []).append(e.size)
    for s, sizes in sorted(per.items()):
        click.echo(f"{s:<12} {len(sizes):5d} entries {ca.human(sum(sizes)):>12}")
    click.echo(f"{'all':<12} {sum(len(v) for v in per.values()):5d} entries "
               f"{ca.human(sum(sum(v) for v in per.values())):>12}")


@cache_group.command("verify")
@STAGE
@click.option("--fix", is_flag=True, help="Move each damaged entry aside into <cache>/.quarantine/ (the stage then "
                                          "builds it again when it is next needed).")
def verify(stage: str | None, fix: bool) -> None:
    """Re-hash every file of every entry against its manifest; exit 1 when any entry is damaged."""
    # lazy: a command imports what it runs only when it runs, so `siamdepth --help` and the others start quicker
    from pipeline.io import cache_admin as ca

    n = len(ca.entries(command_cache().root, stage=stage))
    bad = ca.verify(command_cache().root, stage=stage, fix=fix)
    for e, problem in bad:
        click.echo(f"damaged: {e.stage}/{e.key}: {problem}" + ("" if fix else " (--fix moves it aside)"))
    click.echo(f"{n} entries verified, {len(bad)} damaged")
    if bad:
        sys.exit(1)


@cache_group.command("gc")
@click.option("--keep-latest/--no-keep-latest", default=True, show_default=True,
              help="Keep what the latest pointers name (the networks, dataset ... later commands take by default), "
                   "what they depend on and what was built on them alone (their infer, adapt, eval results). "
                   "Other training runs, e.g. eval-seeds' ones, go unless kept with --keep.")
@click.option("--keep", "keep", multiple=True, metavar="KEY", help="Also keep this entry and what it depends on "
                                                                    "(repeatable).")
@click.option("--older-than", "older_than", type=click.FloatRange(min=0), default=None, metavar="DAYS",
              help="Only remove entries made more than DAYS days ago.")
@click.option("--dry-run", is_flag=True, help="Print what would go, remove nothing.")
def gc(keep_latest: bool, keep: tuple[str, ...], older_than: float | None, dry_run: bool) -> None:
    """Remove the entries nothing kept needs, printing each and the space freed. Never touches data/, outputs/,
    or a running stage's lock, temporary or work folder; run it while no other siamdepth command runs."""
    # lazy: a command imports what it runs only when it runs, so `siamdepth --help` and the others start quicker
    from pipeline.io import cache_admin as ca

    if not keep_latest and not keep and older_than is None:
        raise SiamdepthError("--no-keep-latest without --keep KEY or --older-than DAYS would remove every entry; "
                             "say what to keep or how old an entry must be")
    known = {e.key for e in ca.entries(command_cache().root)}
    unknown = [k for k in keep if k not in known]
    if unknown:
        raise SiamdepthError(f"--keep {unknown[0]}: no such cache entry (siamdepth cache ls lists them)")
    plan = ca.gc_plan(command_cache().root, keep_latest=keep_latest, keep=keep, older_than_days=older_than)
    gone = []
    for e in plan:
        if dry_run:
            click.echo(f"would remove {e.stage}/{e.key} ({ca.human(e.size)})")
        elif ca.remove(e):
            click.echo(f"removed {e.stage}/{e.key} ({ca.human(e.size)})")
            gone.append(e)
        else:
            click.echo(f"kept {e.stage}/{e.key}: a running stage holds it")
    freed = plan if dry_run else gone
    click.echo(f"{'would free' if dry_run else 'freed'} {ca.human(sum(e.size for e in freed))} in {len(freed)} entries")


@cache_group.command("clear")
def clear() -> None:
    """Remove the whole cache root (every trained network, dataset and result in it; data/ and outputs/ stay).
    Refused, removing nothing, when the folder holds a file no siamdepth stage wrote."""
    # lazy: a command imports what it runs only when it runs, so `siamdepth --help` and the others start quicker
    from pipeline.io import cache_admin as ca

    root = command_cache().root
    click.echo(f"removed {root} ({ca.human(ca.clear(root))})")
