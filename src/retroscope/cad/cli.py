"""`retroscope cad ...`: the CAD verbs. Imports build123d only when a verb runs."""

from __future__ import annotations

from pathlib import Path
import typer

cad_app = typer.Typer(help="Printable adapter parts from a microscope's measurement sheet (needs the [cad] extra).",
                      no_args_is_help=True)


def _fail(message: str, code: int = 2) -> None:
    typer.secho(f"error: {message}", err=True, fg=typer.colors.RED)
    raise typer.Exit(code)


@cad_app.command("build")
def cad_build_cmd(
    sheet: Path = typer.Argument(..., help="Measurement sheet (TOML); see docs/cad.md, or `retroscope cad "
                                 "examples` for the shipped ones."),
    out: Path = typer.Option(..., "--out", help="Folder for the parts (STL, 3MF, STEP), pictures and report."),
    pictures: bool = typer.Option(True, "--pictures/--no-pictures", help="Render the PNG previews."),
) -> None:
    """Build every adapter part, check it, and write report.json and report.md. Exit 0 when every check
    passes, 1 when a check fails (the report says which), 2 for a bad or impossible sheet."""
    try:
        from retroscope.cad.build import build
        from retroscope.cad.geometry import SheetConflict
        from retroscope.cad.sheet import SheetError
    except ImportError as exc:
        _fail(f"the CAD parts need the cad extra: pip install 'retroscope[cad]' ({exc})")
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

    if not sheet.is_file():
        _fail(f"SHEET: no such file: {sheet}")
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), transient=True) as bar:
        task = bar.add_task("reading the sheet", total=None)

        def progress(what: str, done: int, total: int) -> None:
            bar.update(task, description=what, completed=done, total=total)

        try:
            result = build(sheet, out, pictures=pictures, progress=progress)
        except SheetError as exc:
            _fail(str(exc))
        except SheetConflict as exc:
            _fail(str(exc))
    rep = result.report
    d = rep["derived"]
    typer.echo(f"{rep['sheet']['name']}: {len(rep['parts'])} parts in {out}/ (STL, 3MF, STEP), report.md, report.json")
    typer.echo(f"  {d['gear_module']['why']}")
    for a, ax in d["axes"].items():
        typer.echo(f"  {a.upper()}: {ax['pinion']['teeth']}:{ax['sleeve_gear']['teeth']} teeth, centre distance "
                   f"{ax['centre_distance_mm']:.3f} mm, {ax['um_per_step']:.4f} um/step")
    typer.echo(f"  focus: {d['focus']['um_per_step']:.4f} um/step")
    typer.echo(f"  checks: {rep['checks_passed']} passed, {rep['checks_failed']} failed")
    for c in rep["checks"]:
        if not c["passed"]:
            typer.secho(f"  FAIL {c['name']} ({c['subject']}): {c['message']}", fg=typer.colors.RED)
    if not rep["ok"]:
        raise typer.Exit(1)


@cad_app.command("examples")
def cad_examples_cmd() -> None:
    """List the shipped example sheets (copy one and put in your own measurements)."""
    from retroscope.cad import example_sheets

    for name, path in sorted(example_sheets().items()):
        typer.echo(f"{name}: {path}")

