"""The recording and the figures as a person sees them: the blueprint, the web viewer rendered
by headless Chromium, `fleet figures`, and finding shipped scenarios by name."""

import io
import subprocess

import numpy as np
import pytest

from launch.local.supervisor import free_port
from protocol.scenario import load
from tests.fleet.viewer import CHROMIUM, screenshots
from tests.support import FLEET, scenario_path
from world.recording.palette import robot_colours
from world.recording.writer import AVOID_PLOT, PLOTS, blueprint


def _views(container):
    for part in container.contents:
        if hasattr(part, "contents") and not hasattr(part, "origin"):
            yield from _views(part)
        else:
            yield part


def test_the_blueprint_opens_on_sim_time_with_one_plot_per_quantity():
    scenario = load(scenario_path("paper-c-chain5"))
    bp = blueprint(scenario)
    assert bp.time_panel.timeline == "sim_time"
    views = list(_views(bp.root_container))
    names = [str(v.name) for v in views]
    assert "formation in the root's frame" in names and "world" in names and "events" in names
    assert all(name in names for name, _ in PLOTS)
    assert len(PLOTS) == 10  # position and heading error, l, eta, v, w, J*, solve time, latency, separation
    assert AVOID_PLOT[0] not in names  # nothing avoids in the chain
    avoiding = [str(v.name) for v in _views(blueprint(load(scenario_path("crossing-formations"))).root_container)]
    assert AVOID_PLOT[0] in avoiding


def colour_pixels(png: bytes, colours: np.ndarray, tolerance: int = 12) -> list[int]:
    """How many pixels of the image have each colour (within tolerance per channel)."""
    import matplotlib.image

    image = (matplotlib.image.imread(io.BytesIO(png), format="png")[:, :, :3] * 255).astype(int)
    return [int((np.abs(image - c).max(axis=2) <= tolerance).sum()) for c in colours.astype(int)]


@pytest.mark.skipif(CHROMIUM is None, reason="Debian's chromium is not installed (make installs it where apt-get and root are there)")
def test_the_web_viewer_draws_every_robot_in_its_colour(chain_run):
    """Rerun's web viewer on loopback, screenshotted by headless Chromium: the map and the plots
    are drawn, with each of the five robots' colours on screen (50 pixels or more each) (a blank or loading viewer has
    none of them)."""
    colours = robot_colours(5)
    # measured on a rendered viewer: 114 to 7036 pixels per robot (the root's colour is in the
    # thin lines of the all-robot plots only); a blank or loading viewer has 0 of each

    def ready(png):
        return all(n >= 50 for n in colour_pixels(png, colours))

    shot = screenshots(chain_run / "run.rrd", chain_run / "viewer.png", (free_port(), free_port(), free_port()), ready=ready)
    counts = colour_pixels(shot.read_bytes(), colours)
    assert all(n >= 50 for n in counts), counts


def test_fleet_figures_writes_the_papers_kind_of_figures(chain_run):
    result = subprocess.run([*FLEET, "figures", str(chain_run)], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr
    for name in ("trajectories", "errors", "inputs"):
        png, pdf = chain_run / f"{name}.png", chain_run / f"{name}.pdf"
        assert png.stat().st_size > 20_000 and pdf.read_bytes()[:5] == b"%PDF-", name
        counts = colour_pixels(png.read_bytes(), robot_colours(5)[1:])  # every follower drawn in its colour
        least = 10 if name == "trajectories" else 50  # the chain's paths lie on one another: outlines and ends show
        assert all(n >= least for n in counts), (name, counts)
