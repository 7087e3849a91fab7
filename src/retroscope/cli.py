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
from retroscope.cad.cli import cad_app  # noqa: E402  (imports no CAD library until a verb runs)
app.add_typer(cad_app, name="cad")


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
    log: str = typer.Option("", "--log", help="Append every command received to this file ('<unix time> <line>')."),
) -> None:
    """Run the Sangaboard firmware emulator on a pty: prints the /dev/pts/N path, then the symlink; Ctrl-C ends.
    SIGUSR1 pulls the cable (the pty vanishes), SIGUSR2 plugs it back in (as a USB cable fails)."""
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
                           sim_config_path=sim_config or None, command_log=log or None)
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
    signal.signal(signal.SIGUSR1, lambda *_: em.drop_connection())
    signal.signal(signal.SIGUSR2, lambda *_: em.restore_connection())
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


@bench_app.command("faults")
def bench_faults_cmd(
    drops: str = typer.Option("2,40,120", "--drops", help="Link drop lengths, seconds, comma-separated."),
    soak_minutes: float = typer.Option(20.0, "--soak-minutes", min=0, help="Mixed API use with stream clients."),
    quick: bool = typer.Option(False, "--quick", help="CI's short corpus: 3 job kinds, one 2 s drop, a 0.2-min "
                               "soak (outcomes, not times)."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """Issue 16's fault corpus against a real server with the emulator in its own process: e-stop in every job
    kind, link drops, disk full under every writer, 500+ bad requests, a soak with 3 stream clients."""
    import json as _json

    from retroscope.bench.faults import ESTOP_JOBS, QUICK_ESTOP_JOBS, bench_faults

    try:
        drops_s = tuple(float(d) for d in drops.split(",") if d.strip())
    except ValueError:
        fail(f"--drops: give seconds separated by commas (got {drops!r})")
    kw = dict(drops_s=(2.0,), estop_kinds=QUICK_ESTOP_JOBS, soak_minutes=0.2) if quick else \
        dict(drops_s=drops_s, estop_kinds=tuple(ESTOP_JOBS), soak_minutes=soak_minutes)
    result = bench_faults(**kw, say=lambda m: typer.echo(m, err=True))
    typer.echo(_json.dumps(result) if as_json else _json.dumps(result, indent=1))


# --- Captures: snapshot into the capture library, captures list|export|reference (issue 5, storage) --------

captures_app = typer.Typer(help="The capture library: list, export to QuPath, blank-field references.",
                           no_args_is_help=True)
app.add_typer(captures_app, name="captures")

DataDirOpt = typer.Option(None, "--data-dir", envvar="RETROSCOPE_DATA_DIR",
                          help="Data folder holding the capture library (default: the user data dir).")


def _library(data_dir: Optional[Path], reconcile: bool = True):
    """Open the capture library under `data_dir` (or the default), reporting what a reconcile fixed."""
    from retroscope.storage import CaptureLibrary, CatalogError, default_library_root

    root = data_dir.expanduser().absolute() / "library" if data_dir is not None else default_library_root()
    try:
        lib = CaptureLibrary(root, reconcile=reconcile)
    except (OSError, CatalogError) as exc:
        fail(f"capture library {root}: {exc}")
    rep = lib.last_reconcile
    if rep is not None and not rep.clean:
        typer.secho(f"catalog reconciled: {rep.summary()}", err=True, fg=typer.colors.YELLOW)
        for cid in rep.missing:
            typer.secho(f"  missing files: capture {cid}", err=True, fg=typer.colors.YELLOW)
    return lib


def _sim_at(cfg, objective: str, x_um: float, y_um: float, z_um: Optional[float]):
    """A virtual microscope with its stage placed at (x, y, z) µm (z default: in focus there)."""
    from retroscope.instrument import build_sim_instrument
    from retroscope.sim.clock import VirtualClock

    if objective not in cfg.optics.objectives:
        fail(f"--objective: {objective!r} is not one of {list(cfg.optics.objectives)}")
    inst = build_sim_instrument(cfg, clock=VirtualClock(), objective=objective)
    z = inst.sim.truth_focus_z_um(x_um, y_um, objective) if z_um is None else z_um
    try:
        inst.sim.stage.place_um(x_um, y_um, z)
    except ValueError as exc:
        fail(str(exc))
    return inst, z


def _run_job_with_bar(inst, kind: str, params: dict, label: str):
    import logging

    from retroscope.acquisition import JobParamsError, JobRunner, JobState

    logging.getLogger("retroscope.jobs.runner").setLevel(logging.CRITICAL)  # a failure: one clear line

    with JobRunner(inst) as runner, _progress() as bar:
        task = bar.add_task(label, total=100)

        def on_event(ev):
            if ev.event == "progress":
                bar.update(task, completed=round(ev.progress * 100), description=ev.message or label)

        runner.subscribe(on_event)
        try:
            job = runner.submit(kind, params)
        except JobParamsError as exc:
            fail(str(exc))
        try:
            info = runner.wait(job)
        except KeyboardInterrupt:  # Ctrl-C: cancel (the runner stops the stage at once) and say so
            runner.cancel(job)
            info = runner.wait(job, timeout_s=30)
    if info.state == JobState.cancelled:
        fail(f"{kind} cancelled; the stage is stopped")
    if info.state != JobState.completed:
        fail(f"{kind} {info.state.value}: {info.error}")
    return info.result


@app.command("job")
def job_cmd(
    kind: Optional[str] = typer.Argument(None, help="Job kind (`retroscope job --list` lists them)."),
    values: Optional[list[str]] = typer.Argument(None, help="Parameters as NAME=VALUE (VALUE read as JSON when "
                                                "it parses, else as text), e.g. rows=2 'axes=[\"x\"]'."),
    list_kinds: bool = typer.Option(False, "--list", help="List every job kind and its parameters (with defaults)."),
    objective: str = typer.Option("4x", "--objective", help="Objective name from the sim config."),
    config_dir: Optional[Path] = typer.Option(None, "--config-dir", envvar="RETROSCOPE_CONFIG_DIR",
                                              help="Profile folder (default: the user config dir)."),
    sim_config: Optional[Path] = SimConfigOpt,
    as_json: bool = typer.Option(False, "--json", help="Print the result as one JSON object."),
) -> None:
    """Any job kind on the virtual microscope, its parameters from the job's own schema (the verb of a new
    job kind: nothing to add here)."""
    from retroscope.instrument import build_sim_instrument, open_session
    from retroscope.jobs import UnknownJobKind, job_class, job_classes
    from retroscope.sim.clock import VirtualClock

    if list_kinds or kind is None:
        for cls in job_classes():
            typer.echo(cls.kind)
            for name, f in cls.Params.model_fields.items():
                default = "required" if f.is_required() else f"default {f.get_default(call_default_factory=True)!r}"
                typer.echo(f"    {name} ({default}){': ' + f.description if f.description else ''}")
        return
    try:
        cls = job_class(kind)
    except UnknownJobKind as exc:
        fail(str(exc))
    params: dict = {}
    for item in values or []:
        name, sep, text = item.partition("=")
        if not sep or name not in cls.Params.model_fields:
            fail(f"{item!r}: expected NAME=VALUE with NAME one of {', '.join(cls.Params.model_fields)}")
        try:
            params[name] = json.loads(text)
        except ValueError:
            params[name] = text
    if config_dir is not None and "config_dir" in cls.Params.model_fields:
        params.setdefault("config_dir", str(config_dir))
    cfg = _sim_config(sim_config)
    if objective not in cfg.optics.objectives:
        fail(f"--objective: {objective!r} is not one of {list(cfg.optics.objectives)}")
    inst = build_sim_instrument(cfg, clock=VirtualClock(), objective=objective)
    try:
        inst.sim.stage.place_um(0.0, 0.0, inst.sim.truth_focus_z_um(0.0, 0.0, objective))  # a fresh slide, in focus
        open_session(inst, config_dir=config_dir)
        result = _run_job_with_bar(inst, kind, params, kind)
    finally:
        inst.close()
    typer.echo(json.dumps(result) if as_json else "\n".join(f"{k}: {v}" for k, v in result.items()))


@app.command("snapshot")
def snapshot_cmd(
    x_um: float = typer.Option(0.0, "--x-um", help="Stage x (µm)."),
    y_um: float = typer.Option(0.0, "--y-um", help="Stage y (µm)."),
    z_um: Optional[float] = typer.Option(None, "--z-um", help="Stage z (µm); default: in focus there."),
    objective: str = typer.Option("4x", "--objective", help="Objective name from the sim config."),
    name: Optional[str] = typer.Option(None, "--name", help="Capture name (default: type and time)."),
    tags: list[str] = typer.Option([], "--tag", help="Tag (repeatable)."),
    slide_id: Optional[str] = typer.Option(None, "--slide-id", help="Slide id."),
    stain: Optional[str] = typer.Option(None, "--stain", help="Stain, e.g. H&E."),
    operator: Optional[str] = typer.Option(None, "--operator", help="Who took it."),
    notes: Optional[str] = typer.Option(None, "--notes", help="Free text kept with the capture."),
    keep_raw: bool = typer.Option(False, "--keep-raw", help="Also store the uncorrected frame."),
    correct: bool = typer.Option(True, "--correct/--no-correct",
                                 help="Apply the objective's dark/flat references when they exist."),
    out: Optional[Path] = typer.Option(None, "--out", help="Also write a PNG here."),
    as_json: bool = typer.Option(False, "--json", help="Print the result as JSON."),
    data_dir: Optional[Path] = DataDirOpt,
    sim_config: Optional[Path] = SimConfigOpt,
) -> None:
    """Take one frame on the virtual microscope and store it: OME-TIFF in the capture library + catalog row."""
    if out is not None and out.suffix.lower() != ".png":
        fail(f"--out: {str(out)!r} must end in .png")
    cfg = _sim_config(sim_config)
    inst, z = _sim_at(cfg, objective, x_um, y_um, z_um)
    lib = _library(data_dir)
    root = lib.root
    lib.close()
    # µm/px and NA: the calibrated objective profile when there is one, else the stand description's nominal
    # values (never the simulator's truth)
    from retroscope.motion.nominal import camera_mode_widths, nominal_objective_profiles, packaged_stand
    from retroscope.motion.profiles import ProfileError, ProfileStore, default_objective

    nominal = nominal_objective_profiles(packaged_stand(), camera_mode_widths(inst.camera)).get(objective) \
        or default_objective(objective)
    um_per_px, na, scale_from = nominal.um_per_px.get(inst.camera.mode.name), nominal.na, \
        "nominal (no calibrated profile)"

    try:
        profiles = ProfileStore()
        if profiles.has_objective(objective):
            prof = profiles.load_objective(objective)
            if prof.um_per_px.get(inst.camera.mode.name):
                um_per_px, na = prof.um_per_px[inst.camera.mode.name], prof.na
                scale_from = f"profile {profiles.objective_path(objective)}"
    except (ProfileError, ValueError) as exc:
        typer.secho(f"warning: {exc}; using the nominal µm/px", err=True, fg=typer.colors.YELLOW)
    store = {"library": str(root), "um_per_px": um_per_px, "objective_na": na,
             "position_um": {"x_um": x_um, "y_um": y_um, "z_um": z}, "tags": tags, "name": name,
             "slide": {"slide_id": slide_id, "stain": stain, "operator": operator, "notes": notes},
             "keep_raw": keep_raw, "correct": correct}
    result = _run_job_with_bar(inst, "snapshot", {"out": str(out) if out else None, "store": store}, "snapshot")
    if as_json:
        typer.echo(json.dumps({**result, "um_per_px": um_per_px, "um_per_px_from": scale_from}))
        return
    corr = ", ".join(result["corrections"]) or "none"
    typer.echo(f"stored {result['capture_id']}: {result['ome_path']} ({result['width']}x{result['height']}, "
               f"{objective}, x={x_um:g} y={y_um:g} z={z:.2f} µm, corrections: {corr})")
    typer.echo(f"pixel size {um_per_px:g} µm/px: {scale_from}")
    if result.get("raw_path"):
        typer.echo(f"raw frame: {result['raw_path']}")
    if out is not None:
        typer.echo(f"wrote {result['path']}")


def _capture_filters(type_: list[str], tags: list[str], slide_id: Optional[str], since: Optional[str],
                     until: Optional[str], ids: list[str]) -> dict:
    f: dict = {"tags": tags}
    if type_:
        f["type"] = type_
    if slide_id:
        f["slide_id"] = slide_id
    if since:
        f["since"] = since
    if until:
        f["until"] = until
    if ids:
        f["ids"] = ids
    return f


TypeOpt = typer.Option([], "--type", help="snapshot, stack, scan, timelapse or video (repeatable).")
TagOpt = typer.Option([], "--tag", help="Only captures with this tag (repeatable: all must match).")
SlideOpt = typer.Option(None, "--slide-id", help="Only this slide.")
SinceOpt = typer.Option(None, "--since", help="Created at or after (ISO 8601 date or time).")
UntilOpt = typer.Option(None, "--until", help="Created before (ISO 8601 date or time).")


@captures_app.command("list")
def captures_list_cmd(
    type_: list[str] = TypeOpt, tags: list[str] = TagOpt, slide_id: Optional[str] = SlideOpt,
    since: Optional[str] = SinceOpt, until: Optional[str] = UntilOpt,
    sort: str = typer.Option("-created", "--sort", help="created, name, type, size, slide or objective; "
                             "prefix - for descending."),
    page: int = typer.Option(1, "--page", help="Page number (from 1)."),
    page_size: int = typer.Option(50, "--page-size", help="Captures per page (1-1000)."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
    data_dir: Optional[Path] = DataDirOpt,
) -> None:
    """List stored captures (newest first), filtered, sorted and paginated like the gallery."""
    lib = _library(data_dir)
    try:
        result = lib.query(**_capture_filters(type_, tags, slide_id, since, until, []), sort=sort, page=page,
                           page_size=page_size)
    except ValueError as exc:
        fail(str(exc))
    finally:
        lib.close()
    if as_json:
        typer.echo(json.dumps({"total": result.total, "page": result.page, "page_size": result.page_size,
                               "items": [r.model_dump(mode="json") for r in result.items]}))
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"{result.total} captures in {lib.root} (page {result.page}/{result.pages})")
    for col in ("id", "type", "created", "name", "objective", "size", "slide", "tags", "status"):
        table.add_column(col)
    for r in result.items:
        table.add_row(r.id[:12], r.type, f"{r.created.astimezone():%Y-%m-%d %H:%M:%S}", r.name,
                      r.objective or "", f"{r.width}x{r.height}x{r.planes}", r.slide.slide_id or "",
                      ", ".join(r.tags), r.status)
    Console().print(table)


@captures_app.command("export")
def captures_export_cmd(
    qupath: Path = typer.Option(..., "--qupath", help="New (or empty) folder for the QuPath project."),
    ids: list[str] = typer.Option([], "--id", help="Capture id (repeatable; a unique prefix will do)."),
    type_: list[str] = TypeOpt, tags: list[str] = TagOpt, slide_id: Optional[str] = SlideOpt,
    since: Optional[str] = SinceOpt, until: Optional[str] = UntilOpt,
    copy: bool = typer.Option(False, "--copy/--link", help="Copy the images into the project (default: "
                              "reference them where they are)."),
    include_raw: bool = typer.Option(False, "--include-raw", help="Also export the raw frames."),
    data_dir: Optional[Path] = DataDirOpt,
) -> None:
    """Export a selection of captures as a QuPath project (project.qpproj), names and metadata kept."""
    from retroscope.storage import ExportError

    lib = _library(data_dir)
    try:
        full_ids = []
        all_ids = lib.catalog.ids()
        for i in ids:
            hits = [c for c in all_ids if c.startswith(i)]
            if len(hits) != 1:
                fail(f"--id: {i!r} matches {len(hits)} captures (need exactly one)")
            full_ids.append(hits[0])
        filters = _capture_filters(type_, tags, slide_id, since, until, full_ids)
        try:
            first = lib.query(**filters, sort="created", page_size=1000)
            records = list(first.items)
            for p in range(2, first.pages + 1):
                records += lib.query(**filters, sort="created", page=p, page_size=1000).items
        except ValueError as exc:
            fail(str(exc))
        if not records:
            fail("selection: no captures match")
        with _progress() as bar:
            task = bar.add_task("exporting", total=len(records) + 1)
            try:
                project = lib.export_qupath(qupath, [r.id for r in records], copy=copy, include_raw=include_raw,
                                            progress=lambda i, n: bar.update(task, completed=i, total=n))
            except ExportError as exc:
                fail(str(exc))
    finally:
        lib.close()
    typer.echo(f"wrote {project} ({len(records)} captures)")


@captures_app.command("reference")
def captures_reference_cmd(
    kind: str = typer.Option("flat", "--kind", help="flat (blank field) or dark (lamp off)."),
    objective: str = typer.Option("4x", "--objective", help="Objective name from the sim config."),
    frames: int = typer.Option(8, "--frames", help="Frames to average (1-256)."),
    x_um: Optional[float] = typer.Option(None, "--x-um", help="Stage x of an empty field (µm); default: "
                                         "2 mm beyond the specimen's edge."),
    y_um: float = typer.Option(0.0, "--y-um", help="Stage y (µm)."),
    data_dir: Optional[Path] = DataDirOpt,
    sim_config: Optional[Path] = SimConfigOpt,
) -> None:
    """Take a blank-field (flat) or dark reference for an objective on the virtual microscope."""
    from retroscope.acquisition.capture import CapturePipeline, ReferenceStore

    if kind not in ("flat", "dark"):
        fail(f"--kind: {kind!r} is not one of flat, dark")
    cfg = _sim_config(sim_config)
    x = -(cfg.specimen.extent_mm[0] * 500.0 + 2000.0) if x_um is None else x_um
    inst, _ = _sim_at(cfg, objective, x, y_um, None)
    lib = _library(data_dir)
    try:
        pipe = CapturePipeline(inst.camera, objective=objective, references=ReferenceStore(lib.references_dir),
                               illumination=inst.illumination)
        try:
            ref = pipe.acquire_flat(frames) if kind == "flat" else pipe.acquire_dark(frames)
        except ValueError as exc:
            fail(str(exc))
        path = pipe.references.path(kind, objective, ref.mode)
    finally:
        lib.close()
    typer.echo(f"wrote {path} ({kind}, {objective}, {ref.mode}, {frames} frames, mean {ref.image.mean():.1f} DN)")


# --- Calibration and motion benchmark (issue 4: calibrated motion) ----------------------------------------

calibrate_app = typer.Typer(help="Automatic calibrations; each writes its result and a report (JSON + PNG) "
                            "into the profiles.", no_args_is_help=True)
app.add_typer(calibrate_app, name="calibrate")

ConfigDirOpt = typer.Option(None, "--config-dir", envvar="RETROSCOPE_CONFIG_DIR",
                            help="Profile folder (default: the user config dir).")
CalObjectiveOpt = typer.Option("4x", "--objective", help="Objective profile to calibrate.")
CameraModeOpt = typer.Option(None, "--camera-mode", help="Camera mode (default: the current one).")


def _axes(text: str) -> list[str]:
    return [a.strip() for a in text.split(",") if a.strip()]


def _calibrate(kind: str, params: dict, config_dir: Optional[Path], sim_config: Optional[Path], objective: str,
               specimen: str | None = None, label: str = "calibrating") -> dict:
    """Run a calibration job on the virtual microscope with a progress bar (profiles in `config_dir`); print
    where the report is. Its options' defaults are the job's own (tests/test_job_schema.py checks them)."""
    import logging

    from retroscope.instrument import build_sim_instrument
    from retroscope.sim.clock import VirtualClock

    logging.getLogger("retroscope.jobs.runner").setLevel(logging.CRITICAL)  # failures: one clear line
    cfg = _sim_config(sim_config)
    if objective not in cfg.optics.objectives:
        fail(f"--objective: {objective!r} is not one of {list(cfg.optics.objectives)}")
    if specimen is not None and cfg.specimen.kind != specimen:
        typer.echo(f"virtual microscope: a {specimen} slide is put on the stage for this calibration")
        cfg = cfg.with_overrides({"specimen": {"kind": specimen}})
    inst = build_sim_instrument(cfg, clock=VirtualClock(), objective=objective)
    params = {**params, "config_dir": config_dir and str(config_dir)}
    result = _run_job_with_bar(inst, kind, {k: v for k, v in params.items() if v is not None}, label)
    typer.echo(f"report: {result['report']}")
    return result


@calibrate_app.command("pixel-scale")
def calibrate_pixel_scale_cmd(
    objective: str = CalObjectiveOpt,
    camera_mode: Optional[str] = CameraModeOpt,
    points: Optional[str] = typer.Option(None, "--points", help="Manual: 'x1,y1,x2,y2' image points (px)."),
    distance_um: Optional[float] = typer.Option(None, "--distance-um", help="Manual: distance between them (µm)."),
    config_dir: Optional[Path] = ConfigDirOpt,
    sim_config: Optional[Path] = SimConfigOpt,
) -> None:
    """µm/px of an objective from a stage-micrometer image (or two points and a known distance)."""
    pts = None
    if points is not None:
        try:
            v = [float(p) for p in points.split(",")]
            if len(v) != 4:
                raise ValueError
        except ValueError:
            fail(f"--points: expected 'x1,y1,x2,y2' (got {points!r})")
        pts = [(v[0], v[1]), (v[2], v[3])]
    if (pts is None) != (distance_um is None):
        fail("--points and --distance-um go together (the manual fallback)")
    r = _calibrate("calibrate.pixel_scale", {"objective": objective, "camera_mode": camera_mode,
                                             "points_px": pts, "distance_um": distance_um},
                   config_dir, sim_config, objective, specimen=None if pts else "micrometer", label="pixel scale")
    typer.echo(f"{r['objective']} {r['camera_mode']}: {r['um_per_px']:.5f} µm/px ({r['method']}, "
               f"confidence {r['confidence']:.2f})")


@calibrate_app.command("camera-stage")
def calibrate_camera_stage_cmd(
    objective: str = CalObjectiveOpt,
    camera_mode: Optional[str] = CameraModeOpt,
    moves: int = typer.Option(4, "--moves", min=1, help="Measured moves per axis."),
    config_dir: Optional[Path] = ConfigDirOpt,
    sim_config: Optional[Path] = SimConfigOpt,
) -> None:
    """Camera↔stage matrix A (rotation, flips) of an objective from moves along x and y."""
    r = _calibrate("calibrate.camera_stage", {"objective": objective, "camera_mode": camera_mode, "moves": moves},
                   config_dir, sim_config, objective, label="camera-stage")
    typer.echo(f"rotation {r['rotation_deg']:.3f}°, flip_x {r['flip_x']}, flip_y {r['flip_y']}, "
               f"rejected {sum(r['rejected'].values())}")


@calibrate_app.command("stage-scale")
def calibrate_stage_scale_cmd(
    objective: str = CalObjectiveOpt,
    steps: int = typer.Option(200, "--steps", min=1, help="Steps per trial move."),
    n: int = typer.Option(30, "--n", min=2, help="Trials per axis."),
    axes: str = typer.Option("x,y", "--axes", help="Axes, comma separated (x, y)."),
    config_dir: Optional[Path] = ConfigDirOpt,
    sim_config: Optional[Path] = SimConfigOpt,
) -> None:
    """µm/step per axis from n repeated moves with the backlash taken up."""
    r = _calibrate("calibrate.stage_scale", {"objective": objective, "steps": steps, "n": n, "axes": _axes(axes)},
                   config_dir, sim_config, objective, label="stage scale")
    for a in r["axes"]:
        typer.echo(f"{a['axis']}: {a['mean_um_per_step']:.4f} ± {a['sd_um_per_step']:.4f} µm/step "
                   f"(n={a['n']}, rejected {a['rejected']})")


@calibrate_app.command("backlash")
def calibrate_backlash_cmd(
    objective: str = CalObjectiveOpt,
    axes: str = typer.Option("x,y,z", "--axes", help="Axes, comma separated."),
    z_objective: str = typer.Option("20x", "--z-objective", help="Objective used for z (high NA)."),
    reversals: int = typer.Option(4, "--reversals", min=1, help="Reversals per axis."),
    config_dir: Optional[Path] = ConfigDirOpt,
    sim_config: Optional[Path] = SimConfigOpt,
) -> None:
    """Backlash width per axis from reversals (x, y by image shift; z on the flank of the focus curve)."""
    r = _calibrate("calibrate.backlash", {"objective": objective, "z_objective": z_objective,
                                          "reversals": reversals, "axes": _axes(axes)},
                   config_dir, sim_config, objective, label="backlash")
    for a in r["axes"]:
        typer.echo(f"{a['axis']}: {a['steps']:.1f} ± {a['sd_steps']:.1f} steps ({len(a['branches'])} reversals, "
                   f"{a['objective']})")


@calibrate_app.command("offsets")
def calibrate_offsets_cmd(
    objective: str = typer.Option("10x", "--objective", help="Objective whose offsets are measured."),
    reference: str = typer.Option("4x", "--reference", help="Objective the offsets are relative to."),
    yes: bool = typer.Option(False, "--yes", help="Do not ask to confirm the nosepiece change."),
    config_dir: Optional[Path] = ConfigDirOpt,
    sim_config: Optional[Path] = SimConfigOpt,
) -> None:
    """Parfocal and parcentric offsets of an objective relative to a reference objective."""
    if objective == reference:
        fail(f"--objective and --reference are both {objective!r}")
    if not yes:
        typer.echo(f"the job focuses {reference}, then switches to {objective} "
                   "(on a real microscope: turn the nosepiece when asked; here the simulator does it)")
    r = _calibrate("calibrate.offsets", {"objective": objective, "reference": reference},
                   config_dir, sim_config, reference, label="offsets")
    typer.echo(f"{r['objective']} vs {r['reference']}: parfocal {r['parfocal_um']:+.2f} µm, parcentric "
               f"({r['parcentric_um'][0]:+.1f}, {r['parcentric_um'][1]:+.1f}) µm"
               + (" (matrix derived from the reference)" if r["derived"] else ""))


ProfilesOpt = typer.Option("calibrated,truth", "--profiles", help="calibrated (the calibration chain runs first, "
                           "from the nominal profiles, and only its results are used), truth (the simulator's "
                           "mechanics and optics), or both comma separated: the first at the top level, every one "
                           "under by_profiles.")


@calibrate_app.command("all")
def calibrate_all_cmd(
    objective: str = CalObjectiveOpt,
    from_step: str = typer.Option("pixel_scale", "--from-step", help="Start at this step: pixel_scale, "
                                  "camera_stage, stage_scale, backlash or offsets (the ones before are kept)."),
    stage_scale_n: int = typer.Option(10, "--stage-scale-n", min=2, help="x, y stage scale: moves per axis."),
    config_dir: Optional[Path] = ConfigDirOpt,
    sim_config: Optional[Path] = SimConfigOpt,
) -> None:
    """The whole calibration chain from the nominal profiles: pixel scale (stage micrometer), then on tissue
    camera↔stage, stage scale x, y, z, backlash and objective offsets. On the virtual microscope the micrometer
    slide is put on first and swapped for the tissue slide when the job asks for the slide change."""
    import threading

    import retroscope.calibration  # noqa: F401  (registers the jobs)
    from retroscope.acquisition import JobParamsError, JobRunner, JobState
    from retroscope.calibration.chain import SLIDE_CHANGE, STEPS
    from retroscope.instrument import build_sim_instrument
    from retroscope.sim.clock import VirtualClock

    if from_step not in STEPS:
        fail(f"--from-step: {from_step!r} is not one of {', '.join(STEPS)}")
    cfg = _sim_config(sim_config)
    if objective not in cfg.optics.objectives:
        fail(f"--objective: {objective!r} is not one of {list(cfg.optics.objectives)}")
    tissue = cfg.specimen.model_dump(mode="python")
    micrometer_first = from_step == "pixel_scale"
    inst = build_sim_instrument(cfg.with_overrides({"specimen": {"kind": "micrometer"}}) if micrometer_first
                                else cfg, clock=VirtualClock(), objective=objective)
    if micrometer_first:
        typer.echo("virtual microscope: the stage micrometer is on the stage for the pixel scale")
    params = {"objective": objective, "from_step": from_step, "slide_change": micrometer_first,
              "stage_scale_n": stage_scale_n, "config_dir": config_dir and str(config_dir)}
    slide_wanted = threading.Event()
    with JobRunner(inst) as runner, _progress() as bar:
        task = bar.add_task("calibrate all", total=100)

        def on_event(ev):
            if ev.event == "progress":
                bar.update(task, completed=round(ev.progress * 100), description=ev.message or "calibrate all")
                if (ev.data or {}).get("waiting_for") == SLIDE_CHANGE:
                    slide_wanted.set()

        runner.subscribe(on_event)
        try:
            job = runner.submit("calibrate.all", {k: v for k, v in params.items() if v is not None})
        except JobParamsError as exc:
            fail(str(exc))
        try:
            while not runner.info(job).state.finished:
                if slide_wanted.wait(0.1):
                    slide_wanted.clear()
                    inst.sim.load_slide(tissue)  # the virtual user swaps the slides (same focus surface)
                    bar.console.print("virtual microscope: the tissue slide is on; going on")
                    runner.finish(job)
            info = runner.wait(job)
        except KeyboardInterrupt:  # Ctrl-C: cancel (the runner stops the stage at once) and say so
            runner.cancel(job)
            info = runner.wait(job, timeout_s=30)
    if info.state == JobState.cancelled:
        fail("calibrate all cancelled; the stage is stopped (the steps completed so far are saved)")
    if info.state != JobState.completed:
        fail(f"calibrate all failed: {info.error}")
    s = info.result["summary"]
    for name, v in s.get("um_per_px", {}).items():
        typer.echo(f"pixel scale {name}: {v:.5f} µm/px")
    if "rotation_deg" in s:
        typer.echo(f"camera rotation {s['rotation_deg']:.3f}°, flip_x {s['flip_x']}, flip_y {s['flip_y']}")
    for a, v in s.get("um_per_step", {}).items():
        typer.echo(f"stage scale {a}: {v:.5f} µm/step")
    for a, v in s.get("backlash_steps", {}).items():
        typer.echo(f"backlash {a}: {v:.1f} steps")
    for name, o in s.get("offsets", {}).items():
        typer.echo(f"offsets {name}: parfocal {o['parfocal_um']:+.2f} µm, parcentric ({o['parcentric_um'][0]:+.1f}, "
                   f"{o['parcentric_um'][1]:+.1f}) µm")


@bench_app.command("motion")
def bench_motion_cmd(
    trials: int = typer.Option(10, "--trials", min=1, help="Trials per axis × steps × mode."),
    scale_n: int = typer.Option(30, "--scale-n", min=2, help="Trials per stage-scale calibration."),
    profiles: str = typer.Option("calibrated", "--profiles", help="Profiles of the motion trials: calibrated (what "
                                 "the calibrations above measured from the nominal profiles), truth, or both."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
    sim_config: Optional[Path] = SimConfigOpt,
) -> None:
    """The paper's motion evaluation (Table 3) and ours on the reference virtual microscope: calibrations,
    then raw / sign / slack_state / closed_loop moves, measured from images and from the simulator's truth."""
    from retroscope.bench.motion import bench_motion, targets

    cfg = _sim_config(sim_config)
    with _progress() as bar:
        task = bar.add_task("calibrating", total=100)
        try:
            result = bench_motion(trials, cfg, scale_n=scale_n, profiles=profiles,
                                  progress=lambda msg, f: bar.update(task, completed=round(f * 100), description=msg))
        except ValueError as exc:
            fail(str(exc))
    if as_json:
        typer.echo(json.dumps(result))
        return
    typer.echo(f"pixel scale 4x: {result['pixel_scale'][0]['um_per_px']:.5f} µm/px "
               f"(truth {result['pixel_scale'][0]['truth_um_per_px']})")
    c = result["camera_stage"]
    typer.echo(f"camera rotation {c['rotation_deg']:.3f}° (truth {c['truth_rotation_deg']}), flips "
               f"{c['flip_x']}/{c['flip_y']}")
    for r in result["backlash"]:
        typer.echo(f"backlash {r['axis']}: {r['steps']:.1f} steps (truth {r['truth_steps']:g})")
    for r in result["stage_scale"]:
        typer.echo(f"stage scale {r['axis']} {r['steps']:3d} steps: {r['mean_um_per_step']:.4f} ± "
                   f"{r['sd_um_per_step']:.4f} µm/step (n={r['n']}, truth {r['truth_um_per_step']})")
    typer.echo("")
    typer.echo(f"{'axis':4s} {'steps':>5s} {'mode':12s} {'forward error (µm)':>20s} {'truth':>18s} "
               f"{'reversal (µm)':>16s} {'truth':>16s} {'it':>3s}")

    def ms(s):
        return "—" if s["mean"] is None else f"{s['mean']:8.1f} ± {s['sd']:5.1f}"

    for r in result["motion"]:
        typer.echo(f"{r['axis']:4s} {r['steps']:5d} {r['mode']:12s} {ms(r['forward_error_um']):>20s} "
                   f"{ms(r['forward_error_truth_um']):>18s} {ms(r['reversal_residual_um']):>16s} "
                   f"{ms(r['reversal_residual_truth_um']):>16s} {r['iterations']['median']:3g}")
    typer.echo("")
    for name, ok, fig in targets(result, cfg):
        typer.secho(f"{'met    ' if ok else 'NOT MET'} {name}: {fig}", fg=typer.colors.GREEN if ok else typer.colors.RED)


@bench_app.command("focus")
def bench_focus_cmd(
    frames: int = typer.Option(200, "--frames", min=1, help="Timed focus evaluations."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """Focus-measure time per 1280×720 frame (default region and full frame), median."""
    from retroscope.bench.motion import bench_focus

    result = bench_focus(frames)
    if as_json:
        typer.echo(json.dumps(result))
    else:
        typer.echo(f"centre region  median {result['centre_ms']['median']:.3f} ms  (target <= 3 ms)")
        typer.echo(f"full frame     median {result['full_frame_ms']['median']:.3f} ms")


# --- tile scanning and stitching (issue 6) ----------------------------------------------------------------

@app.command("scan")
def scan_cmd(
    out: Path = typer.Argument(..., help="Scan folder (tiles, tiles.jsonl, scan.json); an existing one resumes."),
    rows: int = typer.Option(3, "--rows", min=1, max=500),
    cols: int = typer.Option(3, "--cols", min=1, max=500),
    overlap: float = typer.Option(15.0, "--overlap", help="Overlap between neighbours, % (1-90)."),
    order: str = typer.Option("snake", "--order", help="snake or raster."),
    objective: str = typer.Option("10x", "--objective"),
    x_um: float = typer.Option(0.0, "--x-um", help="Virtual microscope: stage x of the scan centre (µm)."),
    y_um: float = typer.Option(0.0, "--y-um", help="Virtual microscope: stage y of the scan centre (µm)."),
    focus: str = typer.Option("auto", "--focus", help="auto, none, every or map."),
    skip_empty: bool = typer.Option(False, "--skip-empty", help="Do not keep empty-glass tiles."),
    config_dir: Optional[Path] = typer.Option(None, "--config-dir", help="Profiles folder (calibration)."),
    sim_config: Optional[Path] = SimConfigOpt,
) -> None:
    """Tile scan on the virtual microscope through the scan job (progress bar; resumes an interrupted scan)."""
    from retroscope.acquisition.scan import scan_params_for_cli

    cfg = _sim_config(sim_config)
    inst, _ = _sim_at(cfg, objective, x_um, y_um, None)
    try:
        params = scan_params_for_cli(inst, out=out, rows=rows, cols=cols, overlap=overlap, order=order,
                                     objective=objective, centre=(x_um, y_um), focus=focus, skip_empty=skip_empty,
                                     config_dir=config_dir)
    except ValueError as exc:
        fail(str(exc))
    result = _run_job_with_bar(inst, "scan", params, f"scan {rows}×{cols}")
    typer.echo(json.dumps(result, default=str))


@app.command("stitch")
def stitch_cmd(
    folder: Path = typer.Argument(..., help="A scan folder written by 'retroscope scan'."),
    out: Optional[Path] = typer.Option(None, "--out", help="Mosaic OME-TIFF (default FOLDER/mosaic.ome.tif)."),
    compression: str = typer.Option("zlib", "--compression", help="zlib (lossless), jpeg or none."),
    grid: bool = typer.Option(False, "--grid", help="Grid mosaic from the stage positions, no registration."),
    flat: bool = typer.Option(True, "--flat/--no-flat", help="Flat-field correction estimated from the tiles."),
    reuse_pairs: bool = typer.Option(True, "--reuse-pairs/--register-again",
                                     help="Use the pairs the scan registered while it ran (pairs.jsonl)."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """Stitch a scan folder: register, align globally, blend, write a pyramidal OME-TIFF and tile configs."""
    from retroscope.acquisition.scan import ScanError, stitch_scan_folder

    with _progress() as bar:
        task = bar.add_task("stitching", total=100)
        try:
            result = stitch_scan_folder(folder, out=out, compression=compression, grid=grid, flat=flat,
                                        reuse_pairs=reuse_pairs, progress=lambda f, m: bar.update(task, completed=round(f * 100),
                                                                         description=m))
        except (ScanError, ValueError, OSError) as exc:
            fail(str(exc))
    if as_json:
        typer.echo(json.dumps(result, default=str))
    else:
        typer.echo(f"mosaic {result['mosaic']} ({result['width']}×{result['height']} px), "
                   f"{result['tiles']} tiles, unregistered {result['unregistered']}"
                   + (f", detached groups {result['detached_groups']}" if result.get("detached_groups") else ""))


@bench_app.command("stitch")
def bench_stitch_cmd(
    rows: int = typer.Option(8, "--rows", min=2, max=50),
    cols: int = typer.Option(8, "--cols", min=2, max=50),
    overlap: float = typer.Option(15.0, "--overlap", min=1, max=90),
    peers: bool = typer.Option(True, "--peers/--no-peers", help="Run openflexure-stitching and m2stitch too."),
    work: Optional[Path] = typer.Option(None, "--work", help="Folder for the scans (default: a temp folder)."),
    focus: str = typer.Option("auto", "--focus", help="Scan focus mode: auto (a focus map above 9 tiles, as "
                                                     "a scan does by default), map, every or none."),
    profiles: str = ProfilesOpt,
    large: bool = typer.Option(False, "--large/--no-large", help="Also the variant `large`: a 50×50 scan "
                                                                "(solve, mosaic, memory and CPU per tile)."),
    large_size: int = typer.Option(50, "--large-size", min=2, max=100, help="Rows and columns of `large`."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """Scan, stitch and compare with the truth on the reference virtual microscope at 10x (3 variants)."""
    from retroscope.bench.stitch import run_bench

    if focus not in ("auto", "map", "every", "none"):
        fail(f"--focus: must be auto, map, every or none (got {focus!r})")
    with _progress() as bar:
        task = bar.add_task("bench stitch", total=100)
        try:
            result = run_bench(rows, cols, overlap, work=work, peers=peers, focus=focus, profiles=profiles,
                               large=large, large_size=large_size,
                               progress=lambda f, m: bar.update(task, completed=round(f * 100), description=m))
        except ValueError as exc:
            fail(str(exc))
    typer.echo(json.dumps(result) if as_json else json.dumps(result, indent=1))


@bench_app.command("generalize")
def bench_generalize_cmd(
    n: int = typer.Option(20, "--n", min=1, max=500, help="Microscopes to draw."),
    seed: int = typer.Option(0, "--seed", help="Seed of the drawn set (the same seed, the same microscopes)."),
    work: Optional[Path] = typer.Option(None, "--work", help="Folder for the servers' profiles, data and logs "
                                        "(default: a temp folder). A run interrupted goes on in the same folder: "
                                        "the microscopes it finished are kept (listed as reused)."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """The calibration chain and the workflows on unseen virtual microscopes, through the REST API (a new server
    per microscope): per target how many passed, refused clearly, silently wrong."""
    from retroscope.bench.generalize import bench_generalize

    with _progress() as bar:
        task = bar.add_task("bench generalize", total=100)
        result = bench_generalize(n, seed, work,
                                  progress=lambda f, m: bar.update(task, completed=round(f * 100), description=m))
    if as_json:
        typer.echo(json.dumps(result, default=str))
        return
    typer.echo(json.dumps({k: v for k, v in result.items() if k != "runs"}, indent=1))


@bench_app.command("relocalize")
def bench_relocalize_cmd(
    trials: int = typer.Option(30, "--trials", min=1, max=500, help="Trials per objective (4x and 10x)."),
    session_s: float = typer.Option(600.0, "--session-s", min=0, help="Simulated ordinary-use session for false "
                                                                     "alarms (s)."),
    seed: int = typer.Option(0, "--seed"),
    work: Optional[Path] = typer.Option(None, "--work", help="Folder for the overview (default: a temp folder)."),
    profiles: str = ProfilesOpt,
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """Hand-move detection and re-localization against a 4x overview on the reference virtual microscope."""
    from retroscope.bench.relocalize import run_bench

    with _progress() as bar:
        task = bar.add_task("bench relocalize", total=100)
        try:
            result = run_bench(trials, seed=seed, work=work, session_s=session_s, profiles=profiles,
                               progress=lambda f, m: bar.update(task, completed=round(f * 100), description=m))
        except ValueError as exc:
            fail(str(exc))
    typer.echo(json.dumps(result) if as_json else json.dumps(result, indent=1))


# --- autofocus and focus stacking ---------------------------------------------------------------------------

def _stage_profile(config_dir: Optional[Path]):
    """The stored stage profile (a corrupt or newer one: the command fails naming it)."""
    from retroscope.motion.profiles import ProfileError, ProfileStore

    try:
        return ProfileStore(config_dir).load_stage()
    except ProfileError as exc:
        fail(str(exc))


def _sim_with_motion(cfg, objective: str, x_um: float, y_um: float, z_um: Optional[float], dz_um: float,
                     config_dir: Optional[Path]):
    """A virtual microscope at (x, y, z + dz) with the motion layer on the stored stage profile."""
    from retroscope.instrument import open_session

    inst, z = _sim_at(cfg, objective, x_um, y_um, z_um)
    if z_um is None and dz_um:
        z += dz_um
        try:
            inst.sim.stage.place_um(x_um, y_um, z)
        except ValueError as exc:
            fail(str(exc))
    open_session(inst, config_dir=config_dir, stage_profile=_stage_profile(config_dir))
    return inst, z


@app.command("autofocus")
def autofocus_cmd(
    mode: str = typer.Option("stepped", "--mode", help="stepped (coarse + fine) or sweep (continuous z)."),
    objective: str = typer.Option("4x", "--objective", help="Objective name from the sim config."),
    x_um: float = typer.Option(0.0, "--x-um", help="Stage x (µm)."),
    y_um: float = typer.Option(0.0, "--y-um", help="Stage y (µm)."),
    z_um: Optional[float] = typer.Option(None, "--z-um", help="Start z (µm); default: focus + --defocus-dof."),
    defocus_dof: float = typer.Option(1.5, "--defocus-dof", help="Start this many DOF from focus (sim)."),
    range_dof: Optional[float] = typer.Option(None, "--range-dof", help="Search window in DOF (default 10)."),
    as_json: bool = typer.Option(False, "--json", help="Print the result as JSON."),
    config_dir: Optional[Path] = ConfigDirOpt,
    sim_config: Optional[Path] = SimConfigOpt,
) -> None:
    """Find focus on the virtual microscope with the autofocus job; prints where it ended."""
    cfg = _sim_config(sim_config)
    if objective not in cfg.optics.objectives:
        fail(f"--objective: {objective!r} is not one of {list(cfg.optics.objectives)}")
    inst, z0 = _sim_with_motion(cfg, objective, x_um, y_um, z_um, defocus_dof * cfg.dof_um(objective), config_dir)
    params = {"mode": mode}
    if range_dof is not None:
        params["range_dof"] = range_dof
    result = _run_job_with_bar(inst, "autofocus", params, f"autofocus ({mode})")
    truth = inst.sim.truth_focus_z_um(*inst.sim.truth_stage_um()[:2])
    error = inst.sim.truth_stage_um()[2] - truth
    if as_json:
        typer.echo(json.dumps({**{k: v for k, v in result.items() if k != "samples"}, "truth_error_um": error}))
        return
    typer.echo(f"focus at z = {result['z_um']:.2f} µm (started at {result['start_z_um']:.2f}), "
               f"confidence {result['confidence']:.2f}, {result['frames']} frames; "
               f"virtual microscope truth: {error:+.3f} µm from focus (DOF {result['dof_um']:.3g} µm)")


@app.command("stack")
def stack_cmd(
    planes: int = typer.Option(10, "--planes", help="Number of z planes."),
    step_um: Optional[float] = typer.Option(None, "--step-um", help="z step (µm); default: DOF / 2."),
    objective: str = typer.Option("40x", "--objective", help="Objective name from the sim config."),
    x_um: float = typer.Option(300.0, "--x-um", help="Stage x (µm)."),
    y_um: float = typer.Option(-200.0, "--y-um", help="Stage y (µm)."),
    z_um: Optional[float] = typer.Option(None, "--z-um", help="Centre z (µm); default: in focus there."),
    name: Optional[str] = typer.Option(None, "--name", help="Capture name."),
    as_json: bool = typer.Option(False, "--json", help="Print the result as JSON."),
    data_dir: Optional[Path] = DataDirOpt,
    config_dir: Optional[Path] = ConfigDirOpt,
    sim_config: Optional[Path] = SimConfigOpt,
) -> None:
    """Take a focus stack on the virtual microscope, fuse it, store fused image and planes (OME-TIFF)."""
    cfg = _sim_config(sim_config)
    if objective not in cfg.optics.objectives:
        fail(f"--objective: {objective!r} is not one of {list(cfg.optics.objectives)}")
    inst, z = _sim_with_motion(cfg, objective, x_um, y_um, z_um, 0.0, config_dir)
    lib = _library(data_dir)
    root = lib.root
    lib.close()
    ocfg = cfg.optics.objectives[objective]
    params = {"planes": planes, "store": {"library": str(root), "um_per_px": ocfg.um_per_px, "objective_na": ocfg.na,
                                          "name": name}}
    if step_um is not None:
        params["step_um"] = step_um
    result = _run_job_with_bar(inst, "stack", params, "focus stack")
    if as_json:
        typer.echo(json.dumps(result))
        return
    typer.echo(f"stored {result['capture_id']}: {result['ome_path']} ({result['planes']} planes, step "
               f"{result['step_um']:.3g} µm, fused in {result['fuse_s']:.2f} s)")


@bench_app.command("autofocus")
def bench_autofocus_cmd(
    objectives: list[str] = typer.Option(["4x", "40x"], "--objective", help="Objective (repeatable)."),
    trials: int = typer.Option(50, "--trials", min=1, help="Trials per objective and mode."),
    seed: int = typer.Option(0, "--seed", help="Seed for the random fields and starts."),
    profiles: str = ProfilesOpt,
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
    sim_config: Optional[Path] = SimConfigOpt,
) -> None:
    """Autofocus (stepped and sweep, default parameters) against the simulator's true focus."""
    import logging

    from retroscope.bench.autofocus import bench_autofocus

    logging.getLogger("retroscope.jobs.runner").setLevel(logging.CRITICAL)
    cfg = _sim_config(sim_config)
    try:
        with _progress() as bar:
            task = bar.add_task("autofocus trials", total=len(objectives) * trials * 2)
            result = bench_autofocus(objectives, trials, cfg, seed,
                                     progress=lambda i, n: bar.update(task, completed=i), profiles=profiles)
    except ValueError as exc:
        fail(str(exc))
    if as_json:
        typer.echo(json.dumps(result))
        return
    for prof, res in result["by_profiles"].items():
        for obj, r in res["objectives"].items():
            for mode, m in r["modes"].items():
                typer.echo(f"{prof:10s} {obj:4s} {mode:8s} within DOF/4 {m['within_quarter_dof']:.2%}  median |err| "
                           f"{m['median_abs_error_um']:.3f} µm  frames {m['median_frames']:g}  sim time "
                           f"{m['median_sim_time_s']:.2f} s (one pass {r['one_pass_s']:.2f} s)  failures {m['failures']}")


@bench_app.command("stack")
def bench_stack_cmd(
    profiles: str = ProfilesOpt,
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
    sim_config: Optional[Path] = SimConfigOpt,
) -> None:
    """Focus stacking at 40x on a two-layer section: SSIM of the fused image against the all-in-focus truth."""
    from retroscope.bench.stack import bench_stack

    cfg = _sim_config(sim_config)
    try:
        with _progress() as bar:
            bar.add_task("focus stack", total=None)
            result = bench_stack(cfg, profiles=profiles)
    except ValueError as exc:
        fail(str(exc))
    if as_json:
        typer.echo(json.dumps(result))
        return
    for prof, r in result["by_profiles"].items():
        typer.echo(f"{prof:10s} {r['planes']} planes at 40x: SSIM fused {r['ssim_fused']:.4f}, best plane "
                   f"{r['ssim_best_plane']:.4f}, align + fuse {r['time_s']:.2f} s")


@bench_app.command("stream")
def bench_stream_cmd(
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
    clients: int = typer.Option(3, "--clients", min=1, max=16, help="MJPEG clients reading the live view."),
    pairs: int = typer.Option(2, "--pairs", min=1, max=10, help="Scans without and with the clients, alternated."),
    sim_speed: float = typer.Option(1.0, "--sim-speed", help="Simulated mechanics N times faster (1: real)."),
    sim_config: Optional[Path] = SimConfigOpt,
    hog: int = typer.Option(0, "--hog", min=0, max=16, help="CPU hogs (busy loops) running beside the benchmark; "
                            "the 1-minute load average during the loaded scans is reported (load_1min)."),
) -> None:
    """Live view under load: N clients on the MJPEG stream while a 3×3 scan job runs (fps, latency, slowdown)."""
    from rich.console import Console

    from retroscope.bench.stream import LOADED_TARGET, TARGETS, StreamBenchError, bench_stream, loaded_target_met, \
        targets_met

    if not sim_speed > 0:
        fail(f"--sim-speed: must be > 0 (got {sim_speed})")
    if sim_config is not None:
        _sim_config(sim_config)  # a bad file fails here, naming it
    details: dict = {}
    with Console(stderr=True).status("bench stream") as st:
        try:
            result = bench_stream(clients, pairs=pairs, sim_config=sim_config, sim_speed=sim_speed, hogs=hog,
                                  progress=lambda m: st.update(f"bench stream: {m}"), details=details)
        except StreamBenchError as exc:
            fail(str(exc))
    if as_json:
        typer.echo(json.dumps(result))
        return
    met = targets_met(result, details["width"], details["height"])
    typer.echo(f"{result['clients']} clients at {details['width']}×{details['height']} "
               f"(camera {details['camera_fps']:g} fps, sim speed {details['sim_speed']:g})")
    for key, op in (("fps_min", "≥"), ("latency_ms_p95", "≤"), ("scan_slowdown", "≤")):
        typer.echo(f"  {key:15s} {result[key]:>8g}   target {op} {TARGETS[key]:g}   "
                   f"{'met' if met[key] else 'NOT met'}")
    typer.echo(f"  fps_median {result['fps_median']:g} at load {result['load_1min']:g} ({result['hogs']} hogs): "
               f"issue 17's target ({LOADED_TARGET['clients']} client, load ≥ {LOADED_TARGET['load_1min']:g}, "
               f"≥ {LOADED_TARGET['fps_median']:g} fps) {'met' if loaded_target_met(result) else 'NOT met'}")
    typer.echo(f"  per client fps {details['fps_per_client']}; latency median {details['latency_ms_median']} ms "
               f"over {details['parts']} parts; scans without {[round(s, 2) for s in details['scan_s_without']]} s, "
               f"with {[round(s, 2) for s in details['scan_s_with']]} s")


@bench_app.command("workflow")
def bench_workflow_cmd(
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
    runs: int = typer.Option(1, "--runs", min=1, max=20, help="Fresh sessions, one after the other."),
    out: Optional[Path] = typer.Option(None, "--out", help="Folder for the screenshots (one per step)."),
    sim_speed: float = typer.Option(5.0, "--sim-speed", help="Simulated mechanics N times faster (1: real)."),
    hogs: int = typer.Option(4, "--hogs", min=0, max=32, help="Busy-loop processes kept running (load ≥ 4)."),
    sim_config: Optional[Path] = SimConfigOpt,
) -> None:
    """A newcomer's session through the UI in chromium: wizards, autofocus, 5×5 scan, stitch, go to, snapshot."""
    from rich.console import Console

    from retroscope.bench.workflow import WorkflowBenchError, bench_workflow

    if not sim_speed > 0:
        fail(f"--sim-speed: must be > 0 (got {sim_speed})")
    if sim_config is not None:
        _sim_config(sim_config)
    console = Console(stderr=True)
    try:
        result = bench_workflow(runs, out=out, sim_speed=sim_speed, sim_config=sim_config, hogs=hogs,
                                progress=lambda m: console.print(f"bench workflow: {m}"))
    except WorkflowBenchError as exc:
        fail(str(exc))
    if as_json:
        typer.echo(json.dumps(result))
        return
    for k in ("steps", "failed_steps", "retries", "wall_s", "taps_per_run", "go_to_tile_ncc_min", "false_unverified"):
        typer.echo(f"  {k:20s} {result[k]}")
    for f in result["failures"]:
        typer.echo(f"  run {f['run']} {f['step']}: {f['message']}")


# --- the instrument server (issue 7) -----------------------------------------------------------------------

# --- homing -------------------------------------------------------------------------------------------------

@app.command("home")
def home_cmd(
    axes: str = typer.Option("z", "--axes", help="Axes to home, comma-separated (x, y, z); each needs a switch."),
    max_travel_um: Optional[float] = typer.Option(None, "--max-travel-um", help="Give up if the switch is not met "
                                                  "within this (µm; default 100000 steps)."),
    backoff_um: Optional[float] = typer.Option(None, "--backoff-um", help="First back-off off the switch (µm; "
                                               "default 600 steps); must exceed backlash + switch hysteresis."),
    slow_step_um: Optional[float] = typer.Option(None, "--slow-step-um", help="Increment of the slow "
                                                 "re-approach (µm; default 4 steps): the homing's resolution."),
    final_backoff_um: float = typer.Option(0.0, "--final-backoff-um", help="Afterwards move this far up off the "
                                           "switch (µm; 0: stay on it)."),
    return_to_start: bool = typer.Option(False, "--return-to-start", help="Afterwards go back to where each axis "
                                         "started (z near its focus again), now counted from the switch."),
    config: Optional[Path] = typer.Option(None, "--config", help="Hardware configuration TOML: home the real "
                                          "microscope (default: the virtual one, through the Sangaboard emulator)."),
    sim_speed: float = typer.Option(1.0, "--sim-speed", help="Virtual microscope: mechanics N times faster."),
    as_json: bool = typer.Option(False, "--json", help="Print the result as JSON."),
    config_dir: Optional[Path] = ConfigDirOpt,
    sim_config: Optional[Path] = SimConfigOpt,
) -> None:
    """Home axes on their limit switches (the collision side, low end): z then reads 0 µm at its switch and x/y
    keep their µm. Moves z DOWN to the switch. Ctrl-C cancels (the stage stops)."""
    import logging

    from retroscope.devices.protocols import DeviceError
    from retroscope.instrument import open_session

    if not sim_speed > 0:
        fail(f"--sim-speed: must be > 0 (got {sim_speed})")
    profile = _stage_profile(config_dir)  # before any device is opened
    if config is not None:
        from retroscope.instrument import build_hardware_instrument
        from retroscope.instrument_config import HardwareConfigError, load_hardware_config

        try:
            inst = build_hardware_instrument(load_hardware_config(config))
        except HardwareConfigError as exc:
            fail(f"--config {exc}")
        except DeviceError as exc:
            fail(f"{exc} (`retroscope doctor --config {config}` checks every device)")
    else:
        import tempfile

        from retroscope.instrument import build_sim_instrument
        from retroscope.sim.clock import RealClock

        cfg = _sim_config(sim_config)
        run_dir = Path(tempfile.mkdtemp(prefix="retroscope-home-"))
        inst = build_sim_instrument(cfg, clock=RealClock(sim_speed), serial=True, link_path=run_dir / "sangaboard",
                                    state_path=run_dir / "sangaboard.json")
        inst.sim.stage.place_um(0.0, 0.0, inst.sim.truth_focus_z_um(0.0, 0.0))  # a fresh slide, as `serve` has it
        inst.stage.zero()
    logging.getLogger("retroscope.acquisition.homing").setLevel(logging.ERROR)  # its warnings: printed below
    try:
        open_session(inst, config_dir=config_dir, stage_profile=profile)
        params = {"axes": _axes(axes), "max_travel_um": max_travel_um,
                  "backoff_um": backoff_um, "slow_step_um": slow_step_um, "final_backoff_um": final_backoff_um,
                  "return_to_start": return_to_start}
        result = _run_job_with_bar(inst, "home", {k: v for k, v in params.items() if v is not None},
                                   f"homing {axes}")
        truth = inst.sim.truth_stage_um() if inst.sim is not None else None
    finally:
        inst.close()
    if as_json:
        typer.echo(json.dumps({**result, "truth_stage_um": truth}))
        return
    x, y, z = result["position_um"]
    typer.echo(f"homed {', '.join(result['axes'])}: now at x {x:.2f}, y {y:.2f}, z {z:.3f} µm"
               + ("" if result["position_verified"] else " (x/y position unverified)"))
    for w in result["warnings"]:
        typer.secho(f"warning: {w}", err=True, fg=typer.colors.YELLOW)


@app.command("serve")
def serve_cmd(
    sim: bool = typer.Option(True, "--sim/--no-sim", help="The virtual microscope through the Sangaboard emulator "
                             "and the real serial driver (default); --config implies --no-sim."),
    host: str = typer.Option("127.0.0.1", "--host", help="Address to bind; beyond loopback a token is required."),
    port: int = typer.Option(8000, "--port", min=0, max=65535, help="TCP port (0: any free one)."),
    sim_config: Optional[Path] = SimConfigOpt,
    sim_speed: float = typer.Option(1.0, "--sim-speed", help="Simulated mechanics N times faster (tests)."),
    config: Optional[Path] = typer.Option(None, "--config", help="Hardware configuration TOML (serial port, "
                                          "camera): real hardware, never a fallback to the simulator."),
    config_dir: Optional[Path] = typer.Option(None, "--config-dir", help="Profiles folder (default: the user "
                                              "config dir; its 'sim' subfolder for the virtual microscope)."),
    data_dir: Optional[Path] = typer.Option(None, "--data-dir", envvar="RETROSCOPE_DATA_DIR",
                                            help="Data folder (capture library, scans)."),
    stream_fps: Optional[float] = typer.Option(None, "--stream-fps", help="Live view frame rate (default: the "
                                               "camera mode's)."),
    serial: Optional[str] = typer.Option(None, "--serial", help="Virtual microscope: attach to a Sangaboard (or "
                                         "'retroscope sim sangaboard' in its own process) on this port instead of "
                                         "an emulator inside the server."),
    allow_host: list[str] = typer.Option([], "--allow-host", help="Another name this server answers to (Host and "
                                         "Origin checks); repeat for several. Also RETROSCOPE_ALLOWED_HOSTS=a,b."),
) -> None:
    """Run the instrument server: REST API at /api/v1 (OpenAPI at /docs), live stream, events, touch UI at /."""
    import socket

    import uvicorn

    from retroscope.server import ServerError, build_runtime, create_app
    from retroscope.priority import one_blas_thread, quick_gil_handover
    from retroscope.server.runtime import is_loopback

    if not sim_speed > 0:
        fail(f"--sim-speed: must be > 0 (got {sim_speed})")
    if stream_fps is not None and not 0 < stream_fps <= 120:
        fail(f"--stream-fps: must be in (0, 120] (got {stream_fps})")
    use_sim = sim and config is None
    try:
        rt = build_runtime(sim=use_sim, sim_config=sim_config, sim_speed=sim_speed, config_file=config,
                           config_dir=config_dir, data_dir=data_dir, stream_fps=stream_fps, host=host,
                           serial_port=serial)
    except ServerError as exc:
        fail(exc.message)
    rt.allowed_hosts = list(allow_host)
    sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        rt.close()
        fail(f"--host/--port: cannot bind {host}:{port} ({exc.strerror})")
    bound = sock.getsockname()[1]
    shown = host if ":" not in host else f"[{host}]"
    typer.echo(f"RetroScope ({rt.mode}) at http://{shown}:{bound}/  (API docs: http://{shown}:{bound}/docs)",
               color=False)
    if rt.token is not None and not is_loopback(host):
        tok_file = rt.config_dir / "server-token"
        typer.echo(f"token required beyond loopback: {rt.token}  (stored in {tok_file})")
    app_ = create_app(rt, close_runtime_on_shutdown=True)
    quick_gil_handover()  # the live view's producer gets the GIL back quickly between its OpenCV passes
    one_blas_thread()  # BLAS threads spin against the live view and the jobs on a busy 2-core machine
    cfg = uvicorn.Config(app_, log_level="warning", timeout_graceful_shutdown=2, ws="auto")
    server = uvicorn.Server(cfg)
    try:
        server.run(sockets=[sock])
    finally:
        rt.close()


# --- the Raspberry Pi (issue 8) ----------------------------------------------------------------------------

@app.command("doctor")
def doctor_cmd(
    config: Optional[Path] = typer.Option(None, "--config", help="Hardware configuration TOML (default: the "
                                          "config dir's hardware.toml, then /etc/retroscope/hardware.toml)."),
    config_dir: Optional[Path] = typer.Option(None, "--config-dir", help="Profiles folder."),
    data_dir: Optional[Path] = typer.Option(None, "--data-dir", envvar="RETROSCOPE_DATA_DIR", help="Data folder."),
) -> None:
    """Check every configured device (serial port and firmware, cameras, I2C chips, GPIO), the disk and the
    config; print what was found and what to fix. Exit status 1 when anything is not found."""
    from retroscope.doctor import format_report, run_checks
    from retroscope.motion.profiles import default_config_dir
    from retroscope.storage import default_data_dir

    checks = run_checks(config, config_dir=config_dir or default_config_dir(), data_dir=data_dir or default_data_dir())
    typer.echo(format_report(checks))
    raise typer.Exit(0 if all(c.ok for c in checks) else 1)


inputs_app = typer.Typer(help="The instrument's joystick, focus knob and buttons.", no_args_is_help=True)
app.add_typer(inputs_app, name="inputs")


@inputs_app.command("calibrate-joystick")
def calibrate_joystick_cmd(
    config: Path = typer.Option(..., "--config", help="Hardware configuration TOML with a [joystick] section."),
    config_dir: Optional[Path] = typer.Option(None, "--config-dir", help="Where joystick.toml is saved."),
) -> None:
    """Measure the joystick's resting centre (leave the stick alone) and save it (stop the server first)."""
    from retroscope.inputs.joystick import calibrate_from_config
    from retroscope.motion.profiles import default_config_dir

    try:
        cal, path = calibrate_from_config(config, config_dir or default_config_dir())
    except (ValueError, RuntimeError) as exc:
        fail(str(exc))
    typer.echo(f"joystick centre: x {cal.centre_x_v:.3f} V, y {cal.centre_y_v:.3f} V -> {path}")



# --- telepathology: publish a slide to the PACS (retroscope.acquisition.publish, docs/telepathology.md) -------

@app.command("publish")
def publish_cmd(
    capture: str = typer.Argument(..., help="The stitched slide's capture id (or the first characters of it)."),
    data_dir: Optional[Path] = DataDirOpt,
    config_dir: Optional[Path] = ConfigDirOpt,
    max_attempts: Optional[int] = typer.Option(None, "--max-attempts", min=1,
                                               help="Give up after this many attempts (default: keep retrying "
                                                    "while the PACS does not answer)."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """Publish a stitched slide to the PACS of pacs.toml as DICOM WSI (resumable; nothing is sent twice)."""
    from retroscope.acquisition import publish as _publish  # noqa: F401  (registers "publish")

    lib = _library(data_dir, reconcile=False)
    try:
        ids = [i for i in lib.catalog.ids() if i.startswith(capture)]
        root = lib.root
    finally:
        lib.close()
    if len(ids) != 1:
        fail(f"CAPTURE: {capture!r} matches {'no capture' if not ids else f'{len(ids)} captures'} in {root} "
             "(give more of the id: 'retroscope captures list')")
    params = {"capture_id": ids[0], "library": str(root), "max_attempts": max_attempts,
              "config_dir": str(config_dir) if config_dir else None}
    result = _run_job_with_bar(None, "publish", params, "publishing")
    if as_json:
        typer.echo(json.dumps(result))
    else:
        typer.echo(f"{result['state']}: {result['sent']}/{result['instances']} instances of capture "
                   f"{result['published_id']} in study {result['study_uid']} at {result['pacs_url']}"
                   + (f" ({result['last_error']})" if result["last_error"] else ""))


@bench_app.command("publish")
def bench_publish_cmd(
    rows: int = typer.Option(10, "--rows", min=2, max=30, help="Tiles of the scanned slide."),
    cols: int = typer.Option(10, "--cols", min=2, max=30),
    outage_s: float = typer.Option(20.0, "--outage-s", min=0, help="How long the PACS is down mid-publish."),
    lab: int = typer.Option(3, "--lab", min=0, max=10, help="Instruments publishing at once (0: skip)."),
    work: Optional[Path] = typer.Option(None, "--work", help="Folder for the scan, library and PACS (default: temp)."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """Scan and stitch a slide at 10x on the virtual microscope, convert it to DICOM WSI, publish it to a real
    Orthanc (with an outage mid-publish), read it back; then a lab of instruments publishing at once."""
    from retroscope.bench.publish import run_bench

    with _progress() as bar:
        task = bar.add_task("bench publish", total=100)
        try:
            result = run_bench(rows, cols, outage_s=outage_s, lab=lab, work=work,
                               progress=lambda f, m: bar.update(task, completed=round(f * 100), description=m))
        except RuntimeError as exc:
            fail(str(exc))
    typer.echo(json.dumps(result) if as_json else json.dumps(result, indent=1))


if __name__ == "__main__":
    app()
