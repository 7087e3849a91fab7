"""The `retroscope` command. Each verb starts library code (jobs, the simulator, benchmarks); none holds a workflow."""

from __future__ import annotations

import typer

app = typer.Typer(help="RetroScope: a motorized, digitized, calibrated vintage microscope.",
                  no_args_is_help=True, add_completion=False)
sim_app = typer.Typer(help="The virtual microscope.", no_args_is_help=True)
bench_app = typer.Typer(help="Benchmarks; each prints JSON with --json.", no_args_is_help=True)
app.add_typer(sim_app, name="sim")
app.add_typer(bench_app, name="bench")


def fail(message: str) -> None:
    """Stop with a clear message and exit status 2 (bad input), never a traceback."""
    typer.secho(f"error: {message}", err=True, fg=typer.colors.RED)
    raise typer.Exit(2)


if __name__ == "__main__":
    app()
