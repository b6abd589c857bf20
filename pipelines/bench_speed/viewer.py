"""The viewer's rows of ``bench_speed``: the size of ``mmflow view``'s page for a 60-frame
sequence and the time headless Chromium takes to open it (navigation start to the load
event, when the first frame has been drawn), with the browser's own start-up beside it."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from mmflow_data.prepare import PrepareConfig, prepare
from mmflow_data.synth import SynthConfig, synthesize
from mmflow_data.view import write_view

#: What the page must meet on this machine: open within 3 s, weigh at most 25 MB.
LOAD_TARGET_MS = 3000.0
SIZE_TARGET_MB = 25.0
#: A subject 3.2-3.6 m from the radar returns about 430 points a frame, the sequence size the target is set for.
DISTANCE_M = (3.2, 3.6)
#: Put first in <head>: at the load event (the page draws its first frame before it) the
#: time since navigation start and whether the page said it was ready.
PROBE = (
    '<script>addEventListener("load",()=>{const o=document.createElement("pre");o.id="probe";'
    "o.textContent=JSON.stringify({load_ms:performance.now(),ready:document.body.dataset.ready,"
    "errors:window.mmflowErrors});document.body.appendChild(o);});</script>"
)
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--host-resolver-rules=MAP * ~NOTFOUND", "--window-size=1200,800")


def chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


def open_page(browser: str, page: Path, home: Path) -> tuple[float, dict]:
    """(wall seconds of the browser run, what the probe saw) for one headless load."""
    t0 = time.perf_counter()
    dom = subprocess.run(
        [browser, *CHROMIUM_FLAGS, "--dump-dom", page.as_uri()],
        capture_output=True,
        text=True,
        timeout=120,
        env={"HOME": str(home), "PATH": "/usr/bin:/bin"},
    ).stdout
    wall = time.perf_counter() - t0
    found = re.search(r'<pre id="probe">([^<]*)</pre>', dom)
    return wall, json.loads(found.group(1).replace("&quot;", '"')) if found else {}


def bench_viewer(repeats: int, frames: int = 60) -> list[dict]:
    """The page's size and load time for one synthetic sequence of ``frames`` frames."""
    browser = chromium()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        cfg = SynthConfig(train_sequences=1, test_scenes=(), frames=frames, seed=5, distance_m=DISTANCE_M)
        synthesize(tmp / "raw", cfg, progress=False)
        prepare(tmp / "raw", tmp / "shards", PrepareConfig(), progress=False)
        shard = next((tmp / "shards").rglob("*.h5"))
        data = write_view(shard, tmp / "view.html")
        returns = np.mean([len(f["points"]) for f in data["frames"]])
        size_mb = (tmp / "view.html").stat().st_size / 1e6
        what = f"mmflow view page, {frames} frames x {returns:.0f} returns"
        rows = [{"what": f"{what}: file size", "size_mb": size_mb, "note": f"{size_mb:.1f} MB (target <= 25 MB)"}]
        if browser is None:
            return rows + [{"what": f"{what}: load", "note": "no chromium on this machine"}]
        probe = tmp / "probe.html"
        probe.write_text((tmp / "view.html").read_text().replace("<head>", "<head>" + PROBE, 1))
        blank = tmp / "blank.html"
        blank.write_text("<!doctype html><html><head>" + PROBE + "</head><body></body></html>")
        loads, walls, blank_walls = [], [], []
        for _ in range(repeats):
            wall, seen = open_page(browser, probe, tmp)
            if seen.get("ready") != "1" or seen.get("errors"):
                raise RuntimeError(f"the viewer page did not open cleanly: {seen}")
            loads.append(seen["load_ms"])
            walls.append(wall * 1000)
            blank_walls.append(open_page(browser, blank, tmp)[0] * 1000)
    load = float(np.median(loads))
    return rows + [
        {
            "what": f"{what}: navigation start to first frame drawn, headless Chromium",
            "median_ms": load,
            "against": "target",
            "against_ms": LOAD_TARGET_MS,
            "ratio": load / LOAD_TARGET_MS,
            "target": "<= 1",
        },
        {
            "what": f"{what}: the whole browser run (start-up included)",
            "median_ms": float(np.median(walls)),
            "against": "the same browser opening an empty page",
            "against_ms": float(np.median(blank_walls)),
            "ratio": float(np.median(np.array(walls) / np.array(blank_walls))),
        },
    ]
