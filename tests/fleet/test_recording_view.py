"""The recording and the figures as a person sees them: the blueprint, the web viewer rendered
by headless Chromium at the start, the middle and the end of a run (five robots through the
fleet, 64 in process), `fleet figures`, and finding shipped scenarios by name."""

import io
import subprocess

import numpy as np
import pytest

from launch.local.supervisor import free_port
from protocol.scenario import load
from tests.fleet.support import read_events
from tests.fleet.viewer import CHROMIUM, Browser
from tests.support import FLEET, scenario_path
from world.recording.blueprint import AVOID_PLOT, CONTROL_PLOTS, ERROR_PLOTS, FLEET_PLOTS, blueprint, follow_extent
from world.recording.palette import robot_colours

WORLD_VIEW = (402, 60, 798, 590)  # x0, y0, x1, y1 of the world view in a 1600 x 1000 screenshot
PLOTS_AREA = (802, 60, 1600, 970)  # the tabs of plots


def _views(container):
    for part in container.contents:
        if hasattr(part, "contents") and not hasattr(part, "origin"):
            yield from _views(part)
        else:
            yield part


def _tabs(bp):
    return next(c for c in _containers(bp.root_container) if type(c).__name__ == "Tabs")


def _containers(container):
    yield container
    for part in getattr(container, "contents", None) or ():
        if not hasattr(part, "origin"):
            yield from _containers(part)


def test_the_blueprint_shows_the_fleet_plots_first_beyond_a_dozen_robots_and_no_empty_cell():
    scenario = load(scenario_path("paper-c-chain5"))
    bp = blueprint(scenario)
    assert bp.time_panel.timeline == "sim_time"
    views = list(_views(bp.root_container))
    names = [str(v.name) for v in views]
    assert {"formation in the root's frame", "world, following the fleet", "events", "mode switches per robot"} <= set(names)
    assert all(name in names for name, _ in FLEET_PLOTS + ERROR_PLOTS + CONTROL_PLOTS)
    assert AVOID_PLOT[0] not in names  # nothing avoids in the chain
    tabs = _tabs(bp)
    assert [str(t.name) for t in tabs.contents] == ["fleet", "errors", "control"] and tabs.active_tab == 1
    for tab in tabs.contents:  # rows of two; only a last row may hold one view, and it spans the width
        rows = [len(row.contents) for row in tab.contents]
        assert all(n == 2 for n in rows[:-1]) and rows[-1] in (1, 2), (tab.name, rows)
    avoiding = [str(v.name) for v in _views(blueprint(load(scenario_path("crossing-formations"))).root_container)]
    assert AVOID_PLOT[0] in avoiding
    assert _tabs(blueprint(load(scenario_path("wedge7-scattered")))).active_tab == 1  # 7 robots: errors
    from protocol.scenario import parse

    assert _tabs(blueprint(parse(_chain(13, 5.0)))).active_tab == 0  # beyond a dozen: fleet


def _chain(n: int, duration: float) -> dict:
    from bench.bench_fleet import chain_scenario

    return chain_scenario(n, duration)


def test_the_world_view_holds_every_robot_at_every_step_of_the_chains(chain_run):
    """The world view follows the fleet's centre: every robot of the run, at every step, is inside
    its bounds (drawn from the scenario before the run)."""
    from protocol.scenario import parse

    runs = [(load(scenario_path("paper-c-chain5")), np.load(chain_run / "trace.npz")["poses"])]
    from launch.analysis.runner import run_in_process

    chain = parse(_chain(20, 20.0))
    runs.append((chain, run_in_process(chain).poses))
    for scenario, poses in runs:
        extent = follow_extent(scenario)
        low, high = extent.min(axis=0), extent.max(axis=0)
        margin = max(25.0, 0.04 * float((high - low).max()))  # as blueprint._bounds
        around = poses[:, :, :2] - poses[:, :, :2].mean(axis=1, keepdims=True)
        assert (around >= low - margin).all() and (around <= high + margin).all(), scenario.name


@pytest.fixture(scope="module")
def browser():
    """One headless Chromium for the module's recordings (each viewer start compiles the viewer's wasm anew, 6-9 s;
    the browser's own start is saved)."""
    if CHROMIUM is None:
        pytest.skip("Debian's chromium is not installed (make installs it where apt-get and root are there)")
    with Browser(free_port()) as b:
        yield b


def colour_pixels(png: bytes, colours: np.ndarray, box=None, tolerance: int = 12) -> list[int]:
    """How many pixels of the image (or of box: x0, y0, x1, y1) have each colour, within tolerance
    per channel after scaling: the viewer draws a robot's dot a little darker at its centre, so a
    pixel p counts for colour c if p is close to a c for a between 0.7 and 1.05."""
    import matplotlib.image

    image = (matplotlib.image.imread(io.BytesIO(png), format="png")[:, :, :3] * 255).astype(float)
    if box is not None:
        x0, y0, x1, y1 = box
        image = image[y0:y1, x0:x1]
    # only pixels of enough colour can count (a pixel within tolerance of a c has a chroma, max - min
    # channel, of at least a chroma(c) - 2 tolerance): the same counts, computed on a few percent of the
    # image (under the viewer's software rasterizer, the whole image took 2-5 s a check)
    colours = colours.astype(float)
    chroma = image.max(axis=2) - image.min(axis=2)
    image = image[chroma >= 0.7 * (colours.max(axis=1) - colours.min(axis=1)).min() - 2 * tolerance - 1e-9]
    counts = []
    for c in colours:
        scale = np.clip((image @ c) / (c @ c), 0.7, 1.05)
        counts.append(int((np.abs(image - scale[..., None] * c).max(axis=-1) <= tolerance).sum()))
    return counts


@pytest.mark.skipif(CHROMIUM is None, reason="Debian's chromium is not installed (make installs it where apt-get and root are there)")
def test_the_web_viewer_shows_every_robot_at_the_start_middle_and_end(chain_run, browser):
    """Rerun's web viewer on loopback, screenshotted by headless Chromium with its time cursor at
    the end (where the viewer opens), 0 and 30 s of the demo's chain: each of the five robots' colours in the world view (a
    blank or loading viewer has none of them), and the followers' plots drawn in their colours."""
    colours = robot_colours(load(scenario_path("paper-c-chain5")))
    # measured on a rendered viewer: 32 to 205 pixels per robot in the world view at these
    # times (its dot, its trail, its predicted path); a blank or loading viewer has 0 of each

    def ready(png):  # drawn: the robots in the world view and the followers' lines in the plots
        return (all(n >= 10 for n in colour_pixels(png, colours, WORLD_VIEW))
                and all(n >= 50 for n in colour_pixels(png, colours[1:], PLOTS_AREA)))

    shots = browser.screenshots(chain_run / "run.rrd", chain_run / "viewer.png", (free_port(), free_port()), ready=ready,
                                times=(0.0, 30.0))  # and the end, where the viewer opens
    for shot in shots:
        png = shot.read_bytes()
        assert all(n >= 10 for n in colour_pixels(png, colours, WORLD_VIEW)), (shot.name, colour_pixels(png, colours, WORLD_VIEW))
        in_plots = colour_pixels(png, colours[1:], PLOTS_AREA)  # the followers' lines (the root's, in separation only, hides)
        assert all(n >= 50 for n in in_plots), (shot.name, in_plots)
    end, start = (shot.read_bytes() for shot in shots[:2])
    assert start != end  # the cursor moved


@pytest.mark.skipif(CHROMIUM is None, reason="Debian's chromium is not installed (make installs it where apt-get and root are there)")
def test_a_64_robot_recording_reads_at_fleet_level(tmp_path, browser):
    """64 robots in process (`fleet run --in-process --record`): the world view holds the root's
    colour, the last robot's and every 7th's between them at the start, middle and end; the plots
    shown are the fleet's (their median, worst and share colours); at most 3 events per robot in
    the top-level list."""
    from protocol.scenario import dumps

    scenario_file = tmp_path / "chain64.toml"
    scenario_file.write_text(dumps(_chain(64, 15.0)))
    rrd = tmp_path / "run.rrd"
    result = subprocess.run([*FLEET, "run", str(scenario_file), "--in-process", "--record", str(rrd)], capture_output=True,
                            text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    events = read_events(rrd)
    assert len(events) <= 3 * 64, len(events)  # (118: 63 entries into X_f, 53 relaxed streaks, all in X_f, done)
    assert any(e == "all 63 followers in X_f" for e in events)
    colours = robot_colours(load(scenario_file))
    sampled = colours[::7].astype(int).tolist() + [colours[-1].tolist()]
    fleet_colours = np.array([(31, 119, 180), (214, 39, 40), (44, 160, 44)])  # median, worst, in X_f

    def ready(png):  # drawn: the sampled robots in the world view and the fleet's lines in the plots
        return (all(n >= 3 for n in colour_pixels(png, np.array(sampled), WORLD_VIEW, tolerance=8))
                and all(n >= 100 for n in colour_pixels(png, fleet_colours, PLOTS_AREA)))

    shots = browser.screenshots(rrd, tmp_path / "viewer64.png", (free_port(), free_port()), ready=ready, times=(0.0, 7.5))
    for shot in shots:
        png = shot.read_bytes()
        found = colour_pixels(png, np.array(sampled), WORLD_VIEW, tolerance=8)
        assert all(n >= 3 for n in found), (shot.name, found)
        assert all(n >= 100 for n in colour_pixels(png, fleet_colours, PLOTS_AREA)), shot.name


def test_fleet_figures_writes_the_papers_kind_of_figures(chain_run):
    result = subprocess.run([*FLEET, "figures", str(chain_run)], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr
    colours = robot_colours(load(scenario_path("paper-c-chain5")))
    for name in ("trajectories", "errors", "inputs"):
        png, pdf = chain_run / f"{name}.png", chain_run / f"{name}.pdf"
        assert png.stat().st_size > 20_000 and pdf.read_bytes()[:5] == b"%PDF-", name
        counts = colour_pixels(png.read_bytes(), colours[1:])  # every follower drawn in its colour
        least = 10 if name == "trajectories" else 50  # the chain's paths lie on one another: outlines and ends show
        assert all(n >= least for n in counts), (name, counts)
