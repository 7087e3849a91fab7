"""The `retroscope` command. Each verb starts library code (jobs, the simulator, benchmarks); none holds a workflow."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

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


def _progress():
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                    transient=True)


def _sim_config(path: Optional[Path]):
    from retroscope.sim.config import SimConfigError, load_sim_config

    try:
        return load_sim_config(path)
    except SimConfigError as exc:
        fail(str(exc))


SimConfigOpt = typer.Option(None, "--sim-config", help="TOML file overriding keys of the reference microscope.")


def _snapshot_sim(cfg, out: Path, x_um: float, y_um: float, z_um: Optional[float], objective: str) -> dict:
    """Place the virtual stage, take one frame through the snapshot job, return its result."""
    from retroscope.acquisition import JobRunner, JobState
    from retroscope.instrument import build_sim_instrument
    from retroscope.sim.clock import VirtualClock

    if objective not in cfg.optics.objectives:
        fail(f"--objective: {objective!r} is not one of {list(cfg.optics.objectives)}")
    inst = build_sim_instrument(cfg, clock=VirtualClock(), objective=objective)
    vm = inst.sim
    z = vm.truth_focus_z_um(x_um, y_um, objective) if z_um is None else z_um
    try:
        vm.stage.place_um(x_um, y_um, z)
    except ValueError as exc:
        fail(str(exc))
    with JobRunner(inst) as runner:
        info = runner.wait(runner.submit("snapshot", {"out": str(out)}))
    if info.state != JobState.completed:
        fail(f"snapshot {info.state.value}: {info.error}")
    return {**info.result, "x_um": x_um, "y_um": y_um, "z_um": z, "objective": objective}


@sim_app.command("snapshot")
def sim_snapshot(
    out: Path = typer.Option(..., "--out", help="PNG file to write."),
    x_um: float = typer.Option(0.0, "--x-um", help="Stage x (µm)."),
    y_um: float = typer.Option(0.0, "--y-um", help="Stage y (µm)."),
    z_um: Optional[float] = typer.Option(None, "--z-um", help="Stage z (µm); default: in focus there."),
    objective: str = typer.Option("4x", "--objective", help="Objective name from the sim config."),
    sim_config: Optional[Path] = SimConfigOpt,
) -> None:
    """Render one frame of the virtual microscope at a stage position and save it as PNG."""
    if out.suffix.lower() != ".png":
        fail(f"--out: {str(out)!r} must end in .png")
    if not out.parent.is_dir():
        fail(f"--out: folder {str(out.parent)!r} does not exist")
    result = _snapshot_sim(_sim_config(sim_config), out, x_um, y_um, z_um, objective)
    typer.echo(f"wrote {result['path']} ({result['width']}x{result['height']}, {objective}, "
               f"x={x_um:g} y={y_um:g} z={result['z_um']:.2f} µm)")


@app.command("demo")
def demo(
    out_dir: Path = typer.Option(Path("demo-frames"), "--out-dir", help="Folder for the frames."),
    sim_config: Optional[Path] = SimConfigOpt,
) -> None:
    """Render a few virtual-microscope frames (each objective, in and out of focus) and say where they are."""
    cfg = _sim_config(sim_config)
    out_dir.mkdir(parents=True, exist_ok=True)
    shots = [(obj, dz) for obj in cfg.optics.objectives for dz in (0.0, 2.0)]
    paths = []
    with _progress() as bar:
        task = bar.add_task("rendering", total=len(shots))
        for obj, dz in shots:
            name = f"{obj}_{'focus' if dz == 0 else f'defocus{dz:g}dof'}.png"
            x, y = 1200.0, -800.0
            from retroscope.sim.optics import Optics

            z = Optics(cfg).focus_z_um(x, y, obj) + dz * cfg.dof_um(obj)
            paths.append(_snapshot_sim(cfg, out_dir / name, x, y, z, obj)["path"])
            bar.advance(task)
    typer.echo(f"virtual microscope frames in {out_dir.resolve()}:")
    for p in paths:
        typer.echo(f"  {p}")


@bench_app.command("sim")
def bench_sim_cmd(
    frames: int = typer.Option(100, "--frames", min=1, help="Fields to render (each: cold, warm, JPEG)."),
    seed: int = typer.Option(0, "--seed", help="Seed for the random fields."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
    sim_config: Optional[Path] = SimConfigOpt,
) -> None:
    """Frame render time of the virtual microscope at random positions, objectives and defocus."""
    from retroscope.bench.sim import bench_sim

    cfg = _sim_config(sim_config)
    with _progress() as bar:
        task = bar.add_task("rendering", total=frames)
        result = bench_sim(frames, cfg, seed, progress=lambda i, n: bar.update(task, completed=i))
    if as_json:
        typer.echo(json.dumps(result))
    else:
        for k in ("render_ms", "render_cold_ms", "render_jpeg_ms"):
            typer.echo(f"{k:16s} median {result[k]['median']:8.2f}  p95 {result[k]['p95']:8.2f}")


# --- Sangaboard: firmware emulator and serial benchmark (issue 3) ---------------------------------------


@sim_app.command("sangaboard")
def sim_sangaboard_cmd(
    link: str = typer.Option("", "--link", help="Stable symlink to publish the port under "
                             "(default: <user runtime dir>/retroscope/sangaboard)."),
    personality: str = typer.Option("v1.0.4", "--personality", help="Firmware to emulate: v1.0.4 or v0.5."),
    speed: float = typer.Option(1.0, "--speed", help="Clock speed factor of the virtual stage (1 = real time)."),
    endstops: bool = typer.Option(False, "--endstops/--no-endstops", help="Compile in the min-endstops module."),
    illumination: bool = typer.Option(False, "--illumination/--no-illumination", help="Compile in the LED module."),
    sim_config: str = typer.Option("", "--sim-config", help="TOML file overriding keys of the reference microscope."),
) -> None:
    """Run the Sangaboard firmware emulator on a pty: prints the /dev/pts/N path, then the symlink; Ctrl-C ends."""
    import signal
    import threading

    from pydantic import ValidationError

    from retroscope.sim.config import SimConfigError
    from retroscope.sim.sangaboard_emulator import EmulatorConfig, default_link_path, make_emulator

    if not speed > 0:
        fail(f"sim sangaboard --speed: must be > 0 (got {speed})")
    try:
        cfg = EmulatorConfig(personality=personality, endstops=endstops, illumination=illumination)
    except ValidationError:
        fail(f"sim sangaboard --personality: {personality!r} is not one of 'v1.0.4', 'v0.5'")
    try:
        em = make_emulator(speed=speed, link_path=link or default_link_path(), config=cfg,
                           sim_config_path=sim_config or None)
    except SimConfigError as exc:
        fail(str(exc))
    try:
        em.start()
    except OSError as exc:
        fail(f"sim sangaboard: cannot create the pty or the link {em.link_path}: {exc}")
    typer.echo(em.pty_path)
    typer.echo(em.path)
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    try:
        while not done.wait(0.5):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        em.close()


@bench_app.command("serial")
def bench_serial_cmd(
    estop_trials: int = typer.Option(10, "--estop-trials", min=1, help="Emergency stops during 5000-step moves."),
    reconnect_trials: int = typer.Option(5, "--reconnect-trials", min=1, help="Port drop-and-return cycles."),
    roundtrips: int = typer.Option(300, "--roundtrips", min=1, help="`p?` queries timed."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """Sangaboard driver over the emulator's pty: e-stop latency, reconnect time, command round trip."""
    import json as _json

    from retroscope.bench.serial import bench_serial

    result = bench_serial(estop_trials, reconnect_trials, roundtrips)
    if as_json:
        typer.echo(_json.dumps(result))
    else:
        typer.echo(f"estop_ms      median {result['estop_ms']['median']:8.2f}  max {result['estop_ms']['max']:8.2f}"
                   "   (target <= 100 ms)")
        typer.echo(f"reconnect_s   median {result['reconnect_s']['median']:8.3f}"
                   "                 (target <= 2 s)")
        typer.echo(f"roundtrip_ms  median {result['roundtrip_ms']['median']:8.3f}  p95 "
                   f"{result['roundtrip_ms']['p95']:8.3f}   (target <= 5 ms)")


if __name__ == "__main__":
    app()
