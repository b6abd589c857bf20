"""``mmflow view``: the page's embedded data equals the shard's, it loads in a real browser
(headless Chromium, network off) without console errors, draws something, and its slider
moves the frame; bad inputs end in one line."""

import os
import shutil
import subprocess

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from mmflow_data.cli import main as mm
from mmflow_data.predictions import PredictionsInfo, write_predictions
from mmflow_data.shards import ShardFile
from mmflow_data.view import part_motion, read_embedded, render_view, view_data

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
#: Headless Chromium with every host name unresolvable, so that the page cannot reach the network.
CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--host-resolver-rules=MAP * ~NOTFOUND",
    "--window-size=1200,800",
    "--virtual-time-budget=20000",
]


@pytest.fixture(scope="module")
def shard(shard_dir):
    return sorted((shard_dir / "train").rglob("*.h5"))[0]


def _mm(a):
    return np.asarray(a, np.float64) * 1000.0


def test_the_embedded_data_is_the_shards_in_mm(shard):
    page = read_embedded(render_view(view_data(shard)))
    sf = ShardFile(shard)
    try:
        assert [f["k"] for f in page["frames"]] == [int(k) for k in sf.ks]
        for entry in page["frames"]:
            fr = sf.frame(entry["k"])
            np.testing.assert_allclose(entry["points"], _mm(fr["points"]), atol=0.006)
            assert entry["part"] == fr["part"].tolist()
            assert entry["has_flow"] == bool(fr["has_flow"])
            if not entry["has_flow"]:
                assert "flow" not in entry
                continue
            np.testing.assert_allclose(entry["flow"], _mm(fr["flow"]), atol=0.006)
            np.testing.assert_allclose(entry["prior"], _mm(fr["prior_doppler"]), atol=0.006)
            np.testing.assert_allclose(entry["bound"], _mm(fr["gt_error_bound_m"]), atol=0.006)
            for p, got in enumerate(entry["parts"]):
                T = fr["part_transforms"][p]
                assert got["valid"] == bool(fr["part_valid"][p])
                if got["valid"]:
                    np.testing.assert_allclose(got["origin_translation_mm"], _mm(T[:3, 3]), atol=0.006)
                    assert got["residual_mm"] == pytest.approx(float(fr["part_residual_mm"][p]), abs=1e-3)
            assert entry["joints"] is not None  # the raw meshes are at hand
    finally:
        sf.close()
    assert page["part_names"][0] == "pelvis" and page["bones"]


def test_a_parts_motion_is_its_rotation_and_its_centroids_displacement():
    """A part turning 30 degrees about z, 3 m from the radar: its angle, its axis, and the
    displacement of its returns' centroid, T c - c, at 30 frames/s; the transform's own
    translation about the origin apart, named so."""
    T = np.eye(4)
    c, s = np.cos(np.radians(30)), np.sin(np.radians(30))
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = [0.001, -0.002, 0.0005]
    bad = np.full((4, 4), np.nan)
    points = np.array([[0.0, 3.0, 0.0], [0.2, 3.0, 0.0], [0.0, 3.2, 0.1]])
    part = np.array([0, 0, 2])
    got = part_motion(
        np.stack([T, bad, T]), np.array([True, True, True]), np.array([1.5, np.nan, 2.0]), points, part, 30.0
    )
    centroid = points[:2].mean(axis=0)
    moved = centroid @ T[:3, :3].T + T[:3, 3] - centroid
    assert got[0]["valid"] and got[0]["angle_deg"] == 30.0 and got[0]["axis"] == [0.0, 0.0, 1.0]
    np.testing.assert_allclose(got[0]["centroid_moved_mm"], moved * 1000, atol=0.006)
    assert got[0]["centroid_speed_m_s"] == pytest.approx(np.linalg.norm(moved) * 30.0, abs=1e-4)
    assert got[0]["origin_translation_mm"] == [1.0, -2.0, 0.5] and got[0]["residual_mm"] == 1.5
    assert got[1] == {"valid": False, "residual_mm": None}
    no_returns = part_motion(np.stack([T]), np.array([True]), None, points[:0], part[:0], 30.0)[0]
    assert no_returns["centroid_moved_mm"] is None and no_returns["angle_deg"] == 30.0


def test_the_page_shows_each_parts_own_motion_not_its_translation_about_the_origin(paper_shard_dir):
    """On a synthetic shard whose flow is the rigid rule's, every part's centroid
    displacement is the mean annotated flow of its returns (within 0.1 mm), and the table
    has no column of the translation about the origin."""
    shard = sorted((paper_shard_dir / "test").rglob("*.h5"))[0]
    html = render_view(view_data(shard))
    page = read_embedded(html)
    checked = 0
    for entry in page["frames"]:
        if not entry.get("parts"):
            continue
        flow, part = np.asarray(entry["flow"]), np.asarray(entry["part"])
        for p, got in enumerate(entry["parts"]):
            if got["valid"] and got["centroid_moved_mm"] is not None:
                np.testing.assert_allclose(got["centroid_moved_mm"], flow[part == p].mean(axis=0), atol=0.1)
                checked += 1
    assert checked > 10
    head = html[html.index('<table id="parts">') : html.index("</thead>")]
    assert "|t|" not in head and "centroid mm/frame" in head and "turn °/frame" in head


#: Put first in <head> by the browser test: records console errors, then once the plot is
#: drawn moves the slider one step as a user would (an input event) and writes what it saw.
PROBE = """<script>
window.probeErrors = [];
const realError = console.error;
console.error = (...a) => { window.probeErrors.push(a.join(" ")); realError(...a); };
addEventListener("error", (e) => window.probeErrors.push(String(e.message)));
addEventListener("load", () => {
  const wait = setInterval(() => {
    if (document.body.dataset.ready !== "1") return;
    clearInterval(wait);
    const label = document.getElementById("frame-label"), before = label.dataset.k;
    const slider = document.getElementById("frame");
    slider.value = Number(slider.value) + 1;
    slider.dispatchEvent(new Event("input"));
    const out = document.createElement("pre");
    out.id = "probe";
    const errors = window.probeErrors.concat(window.mmflowErrors);
    out.textContent = JSON.stringify({before, after: label.dataset.k, errors,
      drawn: window.mmflowView.drawn()});
    document.body.appendChild(out);
  }, 50);
});
</script>"""


@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None, reason="no chromium on this machine ('make test' installs Debian's)")
def test_the_page_loads_in_headless_chromium_and_its_slider_moves_the_frame(shard, tmp_path):
    import json

    from matplotlib.image import imread

    out = tmp_path / "view.html"
    r = CliRunner().invoke(mm, ["view", str(shard), "--out", str(out)])
    assert r.exit_code == 0, r.output
    html = out.read_text()
    assert "<script src=" not in html and "<link" not in html  # everything embedded (the network is off below)
    probe = tmp_path / "probe.html"
    probe.write_text(html.replace("<head>", "<head>" + PROBE, 1))
    env = {**os.environ, "HOME": str(tmp_path)}  # Chromium's profile goes to the test's folder
    dom = subprocess.run(
        [CHROMIUM, *CHROMIUM_FLAGS, "--dump-dom", probe.as_uri()], capture_output=True, text=True, timeout=120, env=env
    ).stdout
    assert '<pre id="probe">' in dom, dom[-2000:]
    seen = json.loads(dom.split('<pre id="probe">', 1)[1].split("</pre>", 1)[0].replace("&quot;", '"'))
    assert seen["errors"] == [] and seen["drawn"]["points"] > 50 and seen["drawn"]["arrows"] > 50
    assert (seen["before"], seen["after"]) == ("0", "1")
    png = tmp_path / "shot.png"
    subprocess.run(
        [CHROMIUM, *CHROMIUM_FLAGS, f"--screenshot={png}", out.as_uri()], capture_output=True, timeout=120, env=env
    )
    image = imread(png)[..., :3]
    assert image.std() > 0.05  # not one colour
    plot_area = image[:, 420:]
    assert (plot_area.min(axis=2) < 0.6).mean() > 0.005  # dark pixels (returns, arrows) in the plot


def test_bad_inputs_end_in_one_line(shard, shard_dir, tmp_path):
    def run(*args):
        r = CliRunner().invoke(mm, ["view", str(shard), *args])
        assert r.exit_code == 2 and "Traceback" not in r.output and len(r.output.strip().splitlines()) == 1, r.output
        return r.output

    assert "no frame in --frames 500:600" in run("--out", str(tmp_path / "a.html"), "--frames", "500:600")
    assert "lies inside" in run("--out", str(shard_dir / "v.html")) or "inside" in run(
        "--out", str(shard_dir / "v.html")
    )
    assert "writes HTML" in run("--out", str(tmp_path / "a.png"))
    (tmp_path / "b.html").write_text("mine")
    assert "--overwrite" in run("--out", str(tmp_path / "b.html"))
    assert (tmp_path / "b.html").read_text() == "mine"
    not_ours = tmp_path / "p.h5"
    with h5py.File(not_ours, "w") as f:
        f["x"] = 1
    assert "not a predictions file" in run("--out", str(tmp_path / "c.html"), "--predictions", str(not_ours))
    other = tmp_path / "other.h5"  # a predictions file of another shard set
    write_predictions(other, PredictionsInfo(method="m"), {"train/elsewhere.h5": "0"}, [])
    assert "has no prediction for shard" in run("--out", str(tmp_path / "c.html"), "--predictions", str(other))
    rel = str(shard.relative_to(shard_dir))
    write_predictions(other, PredictionsInfo(method="m"), {rel: "another fingerprint"}, [])
    assert "another version of shard" in run("--out", str(tmp_path / "c.html"), "--predictions", str(other))


def test_a_frame_without_flow_still_views_with_its_flow_layers_off(shard, tmp_path):
    sf = ShardFile(shard)
    last = int(sf.ks[-1])
    sf.close()
    r = CliRunner().invoke(mm, ["view", str(shard), "--out", str(tmp_path / "v.html"), "--frames", f"{last}:"])
    assert r.exit_code == 0, r.output
    (entry,) = read_embedded((tmp_path / "v.html").read_text())["frames"]
    assert entry["has_flow"] is False and "flow" not in entry and entry["points"]
