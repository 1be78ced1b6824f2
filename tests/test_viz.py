"""Rerun logging: the geometry against (2) and (14) written out, recordings read back with the SDK.

Every recording test opens the .rrd it produced, checks it with `rerun rrd verify`, and reads
its chunks with the SDK's reader (rerun.chunk.RrdReader): which entities exist, which steps and
simulation times they hold, and that the values are the record's.
"""

from __future__ import annotations

import contextlib
import io
import os
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from helpers import ENV, ROOT, assert_same_record, free_port, group_gone, small_scenario
from recordings import RERUN, Entity, read_rrd, verify

from agents.inprocess import run_inprocess
from viz import recording as rec
from viz.live import LoggerProcess
from viz.options import VizOptions, VizOptionsError, logger_argv
from viz.pipe import write_frame
from viz.scene import step_scene
from viz.sinks import windowless_viewer
from viz.static_scene import about_markdown
from world.model.record import RunRecord
from world.model.scenario import Scenario
from world.model.scenario_file import default_scenario
from world.model.steps import LIVE_FIELDS, StepTelemetry
from world.model.unicycle import wrap_angle
from world.runtime.served import encode_scenario
from world.runtime.telemetry import encode_telemetry

# Logged at every step k = 0..K-1; the world view's pose entities also at t_K.
PER_STEP = [
    rec.ROBOT_DESIRED,
    rec.ROBOT_TO_DESIRED,
    rec.ROBOT_PLAN,
    rec.GRAPH_EDGES,
    rec.LEADER_LINKS,
    rec.ERROR_FORMATION,
    rec.ERROR_ROBOT,
    rec.RESIDUAL_BEFORE,
    rec.RESIDUAL_AFTER,
    rec.GENERATIONS,
    rec.DEADLINE_MISSES,
    rec.INPUTS_MISSING,
    rec.STALE_BESTS,
    rec.REFINED,
    rec.BEST_COST,
    rec.CONVERGENCE_CURVES,
    *(plot.path for plot in rec.FIELD_PLOTS),  # a new field's series too
]
WITH_FINAL = [
    rec.ROBOT_POSE,
    rec.ROBOT_HEADING,
    rec.REFERENCE_POINT,
    rec.REFERENCE_HEADING,
    rec.FORMATION_CENTRE,
    rec.FORMATION_FRAME,
]
STATIC = [rec.REFERENCE_PATH, rec.ABOUT, rec.WORLD, rec.CONVERGENCE_AXES, rec.FORMATION_SCREEN]


@pytest.fixture(scope="module")
def tiny_record() -> RunRecord:
    return run_inprocess(small_scenario())


# ---------------------------------------------------------------------------------------------
# Reading recordings back


def check_complete(path: Path, scenario: Scenario) -> dict[str, Entity]:
    """A valid recording with every entity at every step, on simulation time only."""
    verify(path)
    entities = read_rrd(path)
    steps, dt = scenario.step_count, scenario.run.dt_s
    for name in STATIC:
        assert entities[f"/{name}"].static, name
    for names, last in ((PER_STEP, steps - 1), (WITH_FINAL, steps)):
        for name in names:
            entity = entities[f"/{name}"]
            assert entity.steps == list(range(last + 1)), name
            np.testing.assert_allclose(entity.times_s, np.arange(last + 1) * dt, atol=1e-9)
            assert entity.timelines == {rec.TIMELINE_S, rec.TIMELINE_STEP}, name  # no log_time
    assert entities[f"/{rec.ROBOT_TRAIL}"].steps == list(range(1, steps + 1))  # segment k-1 -> k
    return entities


def scalars(entity: Entity) -> np.ndarray:
    return np.array(entity.columns["Scalars:scalars"], dtype=float)


# ---------------------------------------------------------------------------------------------
# Geometry


def test_desired_points_satisfy_the_identity_of_equation_2() -> None:
    """z_je written out from (2): its position part is (N_j + mu_j)(X_jd - X_j), and e_j is it
    rotated into the robot frame; X_jd from (14) written out as a loop."""
    scenario = small_scenario(robots=4)
    rng = np.random.default_rng(7)
    record = run_inprocess(small_scenario(robots=4, duration_s=0.4))
    telemetry = record.telemetry(1)
    states = rng.normal(size=(4, 3)) * [2.0, 2.0, 3.0]
    telemetry = type(telemetry)(**{**telemetry.__dict__, "states": states})
    scene = step_scene(scenario, telemetry)
    ref = scenario.reference.sample(np.array([telemetry.t_s]))[0]
    offsets = scenario.offsets_at(np.array([telemetry.t_s]))[0]
    mu = scenario.mu
    for j, nbrs in enumerate(scenario.neighbors):
        z = mu[j] * (ref[:2] - states[j, :2] + offsets[j])
        xd = mu[j] * ref[:2]
        for i in nbrs:
            z = z + (offsets[j] - offsets[i]) - (states[j, :2] - states[i, :2])
            xd = xd + states[i, :2] - offsets[i]
        xd = xd / (len(nbrs) + mu[j]) + offsets[j]
        np.testing.assert_allclose(scene.desired_xy_m[j], xd, atol=1e-12)
        np.testing.assert_allclose(z, (len(nbrs) + mu[j]) * (xd - states[j, :2]), atol=1e-12)
        c, s = np.cos(states[j, 2]), np.sin(states[j, 2])
        np.testing.assert_allclose(
            scene.error_robot[j, :2], [c * z[0] + s * z[1], -s * z[0] + c * z[1]]
        )
        theta = mu[j] * wrap_angle(ref[2] - states[j, 2]) + sum(
            wrap_angle(states[i, 2] - states[j, 2]) for i in nbrs
        )
        np.testing.assert_allclose(scene.error_robot[j, 2], theta, atol=1e-12)
    q = np.asarray(scenario.mpc.q)
    assert scene.error == pytest.approx(np.sqrt(np.mean(scene.error_robot**2 @ q)))


def test_scene_errors_are_the_records(tiny_record: RunRecord) -> None:
    scenario = tiny_record.resolved_scenario()
    for k in range(len(tiny_record.inputs)):
        scene = step_scene(scenario, tiny_record.telemetry(k))
        assert scene.error == tiny_record.error[k]
        np.testing.assert_array_equal(scene.error_robot, tiny_record.error_robot[k])


# ---------------------------------------------------------------------------------------------
# Options and the command line


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"save": Path("run.txt")}, "--save: must name an .rrd file, got 'run.txt'"),
        ({"save": Path("/no/such/dir/a.rrd")}, "--save: folder '/no/such/dir' does not exist"),
        ({"connect_viewer": "http://host:9876"}, "--connect-viewer: must be rerun+http://"),
        ({"grpc_port": 0}, "--grpc-port: must be in 1..65535, got 0"),
        ({"web_port": 70000}, "--web-port: must be in 1..65535, got 70000"),
        ({"viewer": True, "serve_web": True}, "--viewer and --serve-web: both would use"),
    ],
)
def test_bad_options_name_the_option(kwargs: dict[str, object], message: str) -> None:
    with pytest.raises(VizOptionsError) as info:
        VizOptions(**kwargs)  # type: ignore[arg-type]
    assert str(info.value).startswith(message)


def test_logger_argv_parses_back_to_the_same_options(tmp_path: Path) -> None:
    from viz.__main__ import build_parser
    from viz.options import viz_options_from_args

    options = VizOptions(
        save=tmp_path / "a.rrd",
        connect_viewer="rerun+http://10.0.0.2:9876/proxy",
        serve_web=True,
        grpc_port=9000,
        web_port=9001,
    )
    argv = logger_argv(
        options, run_id="r1", prefix="p/v1", network=("--peer", "tcp/h:1"), owner=4242
    )
    assert argv[:3] == [sys.executable, "-m", "viz"]
    args = build_parser().parse_args(argv[3:])
    assert viz_options_from_args(args) == options
    assert (args.run_id, args.prefix, args.peer, args.owner) == ("r1", "p/v1", ["tcp/h:1"], 4242)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        ([], "give one source"),
        (["--stdin", "--record", "x.npz"], "give one source"),
        (["--stdin"], "no sink"),
        (["--stdin", "--save", "x.txt"], "--save: must name an .rrd file"),
        (["--stdin", "--save", "x.rrd", "--owner", "0"], "--owner: must be a process id"),
    ],
)
def test_cli_refuses_bad_input_with_one_line(argv: list[str], message: str) -> None:
    done = subprocess.run(
        [sys.executable, "-m", "viz", *argv], capture_output=True, text=True, env=ENV, cwd=ROOT
    )
    assert done.returncode == 2
    assert done.stderr.startswith("viz: error: ") and message in done.stderr
    assert done.stderr.count("\n") == 1


def test_viz_imports_no_agents_and_its_options_no_rerun() -> None:
    code = (
        "import sys, viz.options; a = 'rerun' in sys.modules; "
        "import viz.live, viz.__main__, viz.sinks, viz.zenoh_source; "
        "print(a, sorted(m for m in sys.modules if m.split('.')[0] == 'agents'))"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=ENV, cwd=ROOT, check=True
    )
    assert done.stdout.strip() == "False []"


def test_viewer_text_is_ascii() -> None:
    """The viewer's font lacks most mathematical glyphs and aborts on one (seen: U+1D40), so
    every string the viewer shows (view names, series names, labels, the text panel) is ASCII."""
    for name in ("recording.py", "static_scene.py", "blueprint.py"):
        text = (ROOT / "viz" / name).read_text()
        bad = sorted({c for c in text if ord(c) > 127})
        assert not bad, f"{name}: {bad}"
    assert about_markdown(default_scenario()).isascii()


def test_every_live_field_is_plotted_or_drawn_elsewhere() -> None:
    """A field added to ROBOT_STEP_FIELDS reaches the viewer: a FieldPlot or DRAWN_ELSEWHERE."""
    live = {f.name for f in LIVE_FIELDS}
    plotted = {plot.field for plot in rec.FIELD_PLOTS}
    assert live - plotted - rec.DRAWN_ELSEWHERE.keys() == set()
    assert (plotted | rec.DRAWN_ELSEWHERE.keys()) - live == set()  # no stale names
    paths = [plot.path for plot in rec.FIELD_PLOTS]
    assert len(set(paths)) == len(paths) and all(p.startswith(f"{rec.PLOTS}/") for p in paths)


# ---------------------------------------------------------------------------------------------
# Recordings


def test_inprocess_run_records_every_entity_at_every_step(tmp_path: Path) -> None:
    scenario = small_scenario()
    out = tmp_path / "run.rrd"
    with LoggerProcess(scenario, VizOptions(save=out)) as viz:
        record = run_inprocess(scenario, on_step=viz.submit)
    assert viz.process.returncode == 0 and viz.dropped == 0
    entities = check_complete(out, scenario)
    np.testing.assert_array_equal(
        scalars(entities[f"/{rec.ERROR_FORMATION}"])[:, 0], record.error[:-1]
    )
    poses = np.array(entities[f"/{rec.ROBOT_POSE}"].columns["Points2D:positions"])
    np.testing.assert_allclose(poses, record.states[:, :, :2], atol=1e-6)  # float32 on disk


def test_replay_logs_the_record(tmp_path: Path, tiny_record: RunRecord) -> None:
    npz, out = tmp_path / "run.npz", tmp_path / "replay.rrd"
    # In-process runs use no stale bests and no refinement; give each robot-step its own count
    # and a pattern of refined plans to find again.
    stale = np.arange(tiny_record.stale_bests.size).reshape(tiny_record.stale_bests.shape)
    refined = stale % 3 == 1
    tiny_record = replace(tiny_record, stale_bests=stale, refined=refined)
    tiny_record.save(npz)
    done = subprocess.run(
        [sys.executable, "-m", "viz", "--record", str(npz), "--save", str(out)],
        env=ENV,
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stderr
    entities = check_complete(out, tiny_record.resolved_scenario())
    q = np.asarray(tiny_record.resolved_scenario().mpc.q)
    np.testing.assert_array_equal(
        scalars(entities[f"/{rec.ERROR_FORMATION}"])[:, 0], tiny_record.error[:-1]
    )
    np.testing.assert_allclose(
        scalars(entities[f"/{rec.ERROR_ROBOT}"]),
        np.sqrt(np.sum(tiny_record.error_robot[:-1] ** 2 * q, axis=-1)),
        rtol=1e-12,
    )
    np.testing.assert_array_equal(
        scalars(entities[f"/{rec.RESIDUAL_BEFORE}"]), tiny_record.opening_residual
    )
    np.testing.assert_array_equal(
        scalars(entities[f"/{rec.RESIDUAL_AFTER}"]), tiny_record.terminal_residual
    )
    np.testing.assert_array_equal(scalars(entities[f"/{rec.GENERATIONS}"]), tiny_record.generations)
    np.testing.assert_array_equal(scalars(entities[f"/{rec.STALE_BESTS}"]), tiny_record.stale_bests)
    np.testing.assert_array_equal(scalars(entities[f"/{rec.REFINED}"]), np.cumsum(refined, axis=0))
    for plot in rec.FIELD_PLOTS:  # every field's series against the record
        field = np.asarray(getattr(tiny_record, plot.field))
        if plot.kind is rec.PlotKind.LAST_FINITE:
            expected = np.array([[h[np.isfinite(h)][-1] for h in step] for step in field])
        elif plot.kind is rec.PlotKind.VALUE:
            expected = field
        else:
            expected = np.cumsum(field if plot.kind is rec.PlotKind.TOTAL_TRUE else ~field, axis=0)
        np.testing.assert_array_equal(scalars(entities[f"/{plot.path}"]), expected, plot.field)


@contextlib.contextmanager
def fake_viewer() -> Iterator[tuple[subprocess.Popen[bytes], str]]:
    """A Rerun gRPC server without a window (what a viewer listens with), on a free port."""
    if not RERUN.exists():
        pytest.skip("no rerun command beside the interpreter")
    with windowless_viewer(free_port(), 20.0) as viewer:
        yield viewer


def wait_until(condition: Callable[[], bool], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


def viewer_connected(url: str) -> bool:
    """Whether a connection to the viewer's port is established (the logger's gRPC stream)."""
    port = int(url.rsplit(":", 1)[1].split("/")[0])
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            if int(local.rsplit(":", 1)[1], 16) == port and state == "01":  # ESTABLISHED
                return True
    return False


def test_killing_the_viewer_mid_run_changes_nothing(tmp_path: Path) -> None:
    """The record is bit-identical to a run without Rerun; the file gets every step; the loop's
    wall time is not held up (a blocking sink costs seconds: a spawn that cannot open a window
    about 11 s, a dead gRPC connection 5 s at close)."""
    scenario = small_scenario(duration_s=4.0)
    plain = run_inprocess(scenario)
    start = time.perf_counter()
    plain = run_inprocess(scenario)
    plain_s = time.perf_counter() - start
    out = tmp_path / "run.rrd"
    with fake_viewer() as (viewer, url):
        options = VizOptions(save=out, connect_viewer=url)
        with LoggerProcess(scenario, options) as viz:
            waited_s = 0.0

            def on_step(telemetry: StepTelemetry) -> None:
                nonlocal waited_s
                viz.submit(telemetry)
                if telemetry.k == 3:  # let the logger child start and connect, then kill its viewer
                    start = time.perf_counter()
                    wait_until(lambda: viewer_connected(url), 30.0)
                    waited_s = time.perf_counter() - start
                    os.killpg(viewer.pid, signal.SIGKILL)

            start = time.perf_counter()
            record = run_inprocess(scenario, on_step=on_step)
            viz_s = time.perf_counter() - start
    assert_same_record(record, plain)  # but for wall times: the fields that are not deterministic
    assert viz.dropped == 0 and viz.process.returncode == 0
    check_complete(out, scenario)
    # A blocking sink costs 5 s or more; 3 s leaves room for a loaded machine's noise.
    assert viz_s - waited_s < 2 * plain_s + 3.0, (viz_s, waited_s, plain_s)


def test_a_viewer_that_never_answers_does_not_hold_up_the_run(tmp_path: Path) -> None:
    scenario = small_scenario()
    out = tmp_path / "run.rrd"
    url = f"rerun+http://127.0.0.1:{free_port()}/proxy"  # nobody listens there
    start = time.perf_counter()
    viz = LoggerProcess(scenario, VizOptions(save=out, connect_viewer=url))
    run_inprocess(scenario, on_step=viz.submit)
    run_s = time.perf_counter() - start
    assert viz.close(timeout_s=30.0) == 1  # the file is fine; the viewer sink is reported
    assert run_s < 2.0
    check_complete(out, scenario)


DRIVER = textwrap.dedent(
    """
    import sys, time
    from dataclasses import replace
    from pathlib import Path
    from tests.helpers import small_scenario
    from viz.live import LoggerProcess
    from viz.options import VizOptions
    from world.model.record import RunRecord

    # A control loop as the logger sees it: a step every 30 ms (the steps of a short record),
    # for up to 60 s, so that the signal finds the loop running however late the test reads
    # its output (a 3 s loop once ended before the test had read step 5).
    record = RunRecord.load(sys.argv[2])
    scenario = small_scenario(duration_s=400.0)
    with LoggerProcess(scenario, VizOptions(save=Path(sys.argv[1]))) as viz:
        try:
            for k in range(scenario.step_count):
                step = record.telemetry(k % len(record.inputs))
                viz.submit(replace(step, k=k, t_s=k * scenario.run.dt_s))
                print(k, flush=True)
                time.sleep(0.03)
        except KeyboardInterrupt:
            print("interrupted", flush=True)
    sys.exit(130)
    """
)


def test_ctrl_c_leaves_a_complete_valid_recording(tmp_path: Path, tiny_record: RunRecord) -> None:
    """SIGINT to the whole process group (what Ctrl-C does) while an in-process run logs."""
    out, npz = tmp_path / "run.rrd", tmp_path / "run.npz"
    tiny_record.save(npz)
    proc = subprocess.Popen(
        [sys.executable, "-c", DRIVER, str(out), str(npz)],
        env=ENV,
        cwd=ROOT,
        stdout=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    assert proc.stdout is not None
    for line in proc.stdout:
        if line.strip() == "5":
            break
    os.killpg(proc.pid, signal.SIGINT)
    rest = proc.stdout.read().split()
    assert proc.wait(timeout=30) == 130
    assert rest[-1] == "interrupted"
    printed = max([5, *(int(w) for w in rest if w.isdigit())])
    verify(out)
    steps = read_rrd(out)[f"/{rec.ERROR_FORMATION}"].steps
    # Every step handed over before the signal is there (the last one may not be printed yet).
    assert steps == list(range(len(steps))) and printed <= steps[-1] <= printed + 1


# A launcher that started a web-viewer logger, handed it a run and died without stopping it
# (as when SIGKILLed); it prints the logger's pid once the logger serves.
PARENT_THEN_GONE = textwrap.dedent(
    """
    import os, subprocess, sys, time
    frames, log, grpc, web = sys.argv[1:5]
    with open(log, "wb") as err:
        child = subprocess.Popen(
            [sys.executable, "-m", "viz", "--stdin", "--run-id", "t", "--serve-web",
             "--grpc-port", grpc, "--web-port", web],
            stdin=subprocess.PIPE, stdout=err, stderr=err, start_new_session=True,
        )
    child.stdin.write(open(frames, "rb").read())
    child.stdin.close()
    deadline = time.monotonic() + 60
    while b"still serving" not in open(log, "rb").read() and time.monotonic() < deadline:
        time.sleep(0.05)
    print(child.pid, flush=True)
    os._exit(0)
    """
)


def test_a_web_viewer_left_by_its_parent_stops_serving(
    tmp_path: Path, tiny_record: RunRecord
) -> None:
    """Its launcher gone, a logger serving the web viewer stops instead of holding its ports
    for good (it ignores Ctrl-C: its parent owns its lifetime)."""
    frames, log = io.BytesIO(), tmp_path / "viz.log"
    write_frame(frames, encode_scenario(tiny_record.resolved_scenario(), "t"))
    for k in range(4):
        write_frame(frames, encode_telemetry(tiny_record.telemetry(k)))
    (tmp_path / "frames").write_bytes(frames.getvalue())
    parent = subprocess.run(
        [sys.executable, "-c", PARENT_THEN_GONE, str(tmp_path / "frames"), str(log),
         str(free_port()), str(free_port())],
        env=ENV, cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert "still serving" in log.read_text(), log.read_text()
    logger = int(parent.stdout.split()[0])
    deadline = time.monotonic() + 30
    while not group_gone(logger) and time.monotonic() < deadline:  # its own session
        time.sleep(0.1)
    if not group_gone(logger):
        os.killpg(logger, signal.SIGKILL)
        pytest.fail(f"the logger served on after its parent was gone:\n{log.read_text()}")
    assert "this one's owner, is gone; stopping" in log.read_text()


def test_sigterm_to_the_logger_closes_the_recording(tmp_path: Path, tiny_record: RunRecord) -> None:
    scenario = tiny_record.resolved_scenario()
    out = tmp_path / "run.rrd"
    proc = subprocess.Popen(
        [sys.executable, "-m", "viz", "--stdin", "--run-id", "t", "--save", str(out)],
        env=ENV,
        cwd=ROOT,
        stdin=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    assert proc.stdin is not None and proc.stderr is not None
    write_frame(proc.stdin, encode_scenario(scenario, "t"))
    for k in range(4):
        write_frame(proc.stdin, encode_telemetry(tiny_record.telemetry(k)))
    proc.stdin.flush()
    assert proc.stderr.readline().startswith(b"viz: recording t: logging to file")
    time.sleep(1.0)  # it has the scenario; the steps behind it are read in milliseconds
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=30) == 130
    verify(out)
    assert read_rrd(out)[f"/{rec.ERROR_FORMATION}"].steps == [0, 1, 2, 3]


# ---------------------------------------------------------------------------------------------
# A distributed run


def test_distributed_run_is_recorded_and_a_killed_viewer_changes_nothing(
    tmp_path: Path, endpoint: str
) -> None:
    """World, three agents and the logger (file + viewer) on loopback; the viewer is SIGKILLed
    mid-run. The record equals the in-process run's, the file holds every step."""
    import zenoh

    from viz.options import viz_token_key
    from world.runtime.keys import KeySpace
    from world.runtime.session import session_config
    from world.runtime.telemetry import decode_telemetry

    scenario = small_scenario(duration_s=4.0)
    scenario_file = tmp_path / "scenario.json"
    scenario_file.write_text(scenario.to_json())
    expected = run_inprocess(scenario)
    keys = KeySpace("viz-test")
    out, npz = tmp_path / "run.rrd", tmp_path / "run.npz"
    common = ["--run-id", keys.run_id]
    procs: list[subprocess.Popen[bytes]] = []

    def start(argv: list[str]) -> subprocess.Popen[bytes]:
        procs.append(subprocess.Popen(argv, env=ENV, cwd=ROOT))
        return procs[-1]

    steps: list[int] = []
    with (
        fake_viewer() as (viewer, url),
        zenoh.open(session_config(mode="peer", connect=[endpoint])) as session,
    ):
        logger_token = session.liveliness().declare_subscriber(viz_token_key(keys), history=True)

        def on_telemetry(sample: zenoh.Sample) -> None:
            steps.append(decode_telemetry(sample.payload).k)
            if steps[-1] == 2:
                os.killpg(viewer.pid, signal.SIGKILL)

        watch = session.declare_subscriber(keys.telemetry(), on_telemetry)
        try:
            world = start(
                [
                    *(sys.executable, "-m", "world", *common, "--scenario", str(scenario_file)),
                    *("--out", str(npz), "--listen", endpoint),
                ]
            )
            options = VizOptions(save=out, connect_viewer=url)
            logger = start(
                logger_argv(
                    options,
                    run_id=keys.run_id,
                    network=("--peer", endpoint),
                    scenario_file=scenario_file,
                )
            )
            # What a launcher does: the agents start once the logger listens, so no step is lost.
            assert logger_token.recv() is not None
            wait_until(lambda: viewer_connected(url), 30.0)  # so that the kill is mid-stream
            agents = [
                start(
                    [sys.executable, "-m", "agents", *common, "--robot", str(j), "--peer", endpoint]
                )
                for j in range(scenario.robot_count)
            ]
            assert world.wait(timeout=60) == 0
            assert all(a.wait(timeout=30) == 0 for a in agents)
            assert logger.wait(timeout=30) == 0
        finally:
            watch.undeclare()
            logger_token.undeclare()
            for proc in procs:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()
    assert viewer.poll() is not None and 2 in steps  # killed at step 2 of 20
    record = RunRecord.load(npz)
    assert_same_record(record, expected, ignore=frozenset({"dropped_messages"}))
    entities = check_complete(out, scenario)
    np.testing.assert_array_equal(
        scalars(entities[f"/{rec.ERROR_FORMATION}"])[:, 0], record.error[:-1]
    )
