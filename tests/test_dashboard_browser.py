"""The dashboard in a real headless Chromium, against the real fleet.

One fleet for the module: ``revisor up --no-dashboard --listen tcp/127.0.0.1:0 --vehicles 6`` (hub, cameras,
worker, vehicles as real processes), then ``revisor dashboard --connect ... --port 0`` as its own process,
then Debian's ``/usr/bin/chromium`` driven by Python playwright (software WebGL; never ``playwright
install``). What the tests watch is what a user or the fleet would see: pixels of the rendered page, and the
messages on Zenoh (the worker's reported mode, the vehicles' states). Every process group is killed in the
teardown, also when a test fails. Artifacts (screenshots) go to ``test-artifacts/``.
"""

from __future__ import annotations

import contextlib
import math
import re
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from dashboard.model import STATUS_COLORS_RGB, WATCHDOG
from revisor import contract
from tests.conftest import REPO, Procs, Recorder, wait_until

CHROMIUM = Path("/usr/bin/chromium")
ARTIFACTS = REPO / "test-artifacts"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run",
        "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]
VEHICLES = 6

pytestmark = pytest.mark.skipif(
    not CHROMIUM.exists(), reason="/usr/bin/chromium missing (apt-get install -y chromium; .ci/run does)")


def wait_for(predicate, timeout_s: float, what: str, step_s: float = 0.05):
    return wait_until(predicate, timeout_s, what, step_s)


TWO_FRAMES_MS = ("() => new Promise(r => { const t = performance.now(); "
                 "requestAnimationFrame(() => requestAnimationFrame(() => r(performance.now() - t))); })")


def start_fleet(procs: Procs, vehicles: int, replay_dir: Path) -> tuple[str, str]:
    """``revisor up`` without dashboard + ``revisor dashboard``: (endpoint, dashboard url)."""
    up = procs.revisor("up", "up", "--no-dashboard", "--listen", "tcp/127.0.0.1:0",
                       "--vehicles", str(vehicles), "--duration", "400")
    endpoint = procs.wait_line(up, "revisor up: endpoint ", 60.0).split()[3]
    dash = procs.revisor("dashboard", "dashboard", "--connect", endpoint, "--port", "0",
                         "--replay-dir", str(replay_dir))
    url = procs.wait_line(dash, "dashboard: http", 30.0).split()[1]
    return endpoint, url


def warm_up(pg, timeout_s: float = 30.0) -> None:
    """Shader warm-up under SwiftShader: wait until the page paints steadily: two animation frames complete
    quickly (< 150 ms), or, on a loaded machine where they never will, the last three pairs each in < 500 ms
    (the compile stalls of the first frames are over). Go on after ``timeout_s`` in any case: the pixel
    checks decide."""
    pairs_ms: list[float] = []

    def steady() -> bool:
        pairs_ms.append(pg.evaluate(TWO_FRAMES_MS))
        return pairs_ms[-1] < 150 or (len(pairs_ms) >= 3 and max(pairs_ms[-3:]) < 500)
    if not wait_until(steady, timeout_s, step_s=0.2, fail=False):
        print(f"WebGL warm-up: animation frames still slow after {timeout_s:g} s, going on")


# Loading the page is not what these tests judge. On a 2-core CI machine under a 50-vehicle fleet the
# renderer gets little CPU: viser's bundle took 22 s to open its websocket there, and a 30 s bound on the
# first canvas failed although the page came up. The scene's rate and pixels are judged once it is loaded.
PAGE_LOAD_TIMEOUT_MS = 120_000


@contextlib.contextmanager
def browser_page(url: str, warm: bool = True):
    """A headless Chromium page on the dashboard (warmed up unless ``warm`` is False: no pixels to judge);
    ``page.ws_frames`` = arrival times of the websocket frames the page received (scene updates)."""
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory(prefix="revisor-chromium-", ignore_cleanup_errors=True) as profile, \
            sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(profile, executable_path=str(CHROMIUM),
                                                   headless=True, args=ARGS,
                                                   viewport={"width": 1280, "height": 800})
        try:
            pg = ctx.pages[0]
            pg.set_default_timeout(PAGE_LOAD_TIMEOUT_MS)  # a starved renderer is slow, not wrong
            frames: list[float] = []
            pg.on("websocket", lambda ws: ws.on("framereceived", lambda _payload: frames.append(time.time())))
            pg.ws_frames = frames  # type: ignore[attr-defined]
            t_load = time.monotonic()
            pg.goto(url, wait_until="domcontentloaded")
            pg.wait_for_selector("canvas", state="attached")
            pg.get_by_role("button", name="Pause").wait_for()  # GUI arrived => scene arrived
            print(f"dashboard page loaded in {time.monotonic() - t_load:.1f} s")
            if warm:
                warm_up(pg)
            close_notification(pg)
            yield pg
        finally:
            ctx.close()


def close_notification(pg) -> None:
    close = pg.locator(".mantine-Notification-closeButton")  # "Software WebGL rendering detected"
    if close.count():
        close.first.click()


def test_fifty_vehicles_reach_the_browser_at_ten_hz_or_more(procs, tmp_path):
    """Issue 4: 50 vehicles at >= 10 Hz display updates. Runs first, on its own fleet, torn down before the
    module's 6-vehicle fleet starts."""
    _, url = start_fleet(procs, 50, tmp_path)
    with browser_page(url, warm=False) as pg:  # websocket frames and the server's rate: no pixels judged
        wait_for(lambda: pg.get_by_text(re.compile(r"— 50 vehicles")).count() > 0, 30.0, "50 vehicles shown")
        pg.wait_for_timeout(1000)  # settle: the rate is measured from here on
        t0 = time.time()
        pg.evaluate("() => { window.__raf = 0; const f = () => { window.__raf++; requestAnimationFrame(f); };"
                    " requestAnimationFrame(f); }")
        pg.wait_for_timeout(5000)  # (playwright delivers its events only while it is called)
        t1 = time.time()
        paints = pg.evaluate("() => window.__raf") / (t1 - t0)
        updates = sum(1 for t in pg.ws_frames if t0 <= t <= t1) / (t1 - t0)  # type: ignore[attr-defined]
        text = pg.get_by_text(re.compile(r"\d+\.\d Hz, \d+\.\d ms/frame")).first.inner_text()
        screenshot(pg, "dashboard-50-vehicles.png")
    print(f"50 vehicles: {updates:.1f} scene updates/s received by the browser; dashboard says '{text}'; "
          f"software-WebGL paints {paints:.1f} frames/s")
    assert updates >= 10.0, f"only {updates:.1f} updates/s reached the browser ({text})"
    assert float(text.split()[0]) >= 10.0, text


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    """(endpoint, dashboard url, zenoh session, procs) of a running fleet + dashboard."""
    import zenoh

    from revisor.transport import client_config

    procs = Procs(tmp_path_factory.mktemp("fleet"))
    session = None
    try:
        endpoint, url = start_fleet(procs, VEHICLES, tmp_path_factory.mktemp("replays"))
        session = zenoh.open(client_config(endpoint))
        yield endpoint, url, session, procs
    except BaseException:
        procs.dump_logs()
        raise
    finally:
        if session is not None:
            session.close()
        procs.close()


@pytest.fixture(scope="module")
def page(fleet):
    with browser_page(fleet[1]) as pg:
        yield pg


def choose(page, label: str, option: str) -> None:
    page.get_by_label(label, exact=True).click()
    page.get_by_role("option", name=option, exact=True).click()


def latest_states(rec: Recorder) -> dict[str, dict]:
    return {vid: rows[-1][1] for vid, rows in rec.by_vehicle().items()}


def color_pixels(img: np.ndarray, rgb: tuple[int, int, int], tol: int = 18) -> int:
    return int((np.abs(img[:, :, :3].astype(int) - np.array(rgb)).max(axis=-1) <= tol).sum())


def screenshot(page, name: str) -> np.ndarray:
    from PIL import Image

    ARTIFACTS.mkdir(exist_ok=True)
    path = ARTIFACTS / name
    page.screenshot(path=str(path))
    return np.asarray(Image.open(path).convert("RGB"))


# ---------------------------------------------------------------- tests (module order matters a little:
# the scene test runs first, on the fleet as it starts, before any control is used)
def test_page_renders_the_scene_with_status_colours(fleet, page):
    _, _, session, _ = fleet
    states = Recorder(session, contract.ALL_STATES)
    try:
        # The worker is serving every vehicle: no vehicle is held by its watchdog any more.
        wait_for(lambda: len(s := latest_states(states)) == VEHICLES
                 and all(m.get("cmd_status") not in (None, WATCHDOG) for m in s.values()), 30.0,
                 "revised commands for all vehicles")
        t_served = time.time()
        # A few display frames with those statuses: a second of scene updates (the page's websocket frames;
        # playwright delivers its events only while it is called, hence the page's own timeout as the step).
        wait_for(lambda: page.wait_for_timeout(50) or sum(t > t_served for t in page.ws_frames) >= 10,
                 10.0, "scene updates after every vehicle was served", step_s=0.0)
        # The statuses the page must show: those a vehicle held throughout the 1.5 s before the screenshot
        # (the display trails the fleet by the render period plus the browser's paint rate, ~3 frames/s
        # with software WebGL on a loaded machine). Retry a few screenshots before judging.
        for _attempt in range(8):
            t_shot = time.time()
            img = screenshot(page, "dashboard-scene.png")
            # The states up to 0.1 s after the shot have arrived (it used to sleep 0.2 s for them).
            wait_until(lambda t_shot=t_shot: all(rows[-1][0] > t_shot + 0.1
                                                 for rows in states.by_vehicle().values()), 0.2, fail=False)
            held = {}
            for vid, rows in states.by_vehicle().items():
                held[vid] = {m.get("cmd_status") for t, m in rows if t_shot - 1.5 <= t <= t_shot + 0.1}
            steady = {next(iter(a)) for a in held.values() if len(a) == 1} & set(STATUS_COLORS_RGB)
            counts = {st: color_pixels(img, STATUS_COLORS_RGB[st]) for st in STATUS_COLORS_RGB}
            if steady and all(counts[st] >= 40 for st in steady):
                break
            time.sleep(1.0)
    finally:
        states.close()
    # Not blank: the map lines and the panel are there (many distinct, non-white pixels).
    non_white = (img.min(axis=-1) < 200).mean()
    assert non_white > 0.03, f"page looks blank ({non_white:.1%} non-white pixels)"
    assert img[:, :800].std() > 10
    assert steady, f"no vehicle held one status around the screenshots: {held}"
    # Every such status shows in its colour (a 0.45 x 0.18 m box is ~25 x 10 px at this zoom: at least 40
    # pixels of the on-screen colour; the legend's swatches alone give 36).
    for status in steady:
        assert counts[status] >= 40, f"status {status!r} colour not found: pixel counts {counts}, {held}"


def test_switching_the_revision_mode_in_the_page_changes_the_worker_mode(fleet, page):
    _, _, session, _ = fleet
    reports = Recorder(session, contract.key_worker_status())
    done = False
    try:
        for mode in ("off", "obstacles", "full"):
            t_click = time.time()
            choose(page, "Revision mode", mode)
            wait_for(lambda mode=mode, t=t_click: any(msg.get("mode") == mode and ts > t
                                                      for ts, _, msg in reports.snapshot()),
                     5.0, f"the worker to report mode {mode!r}")
            # and the page shows what the worker reports, not only what was clicked
            wait_for(lambda mode=mode: page.get_by_text(re.compile(f"worker reports: {mode}$")).count() > 0,
                     3.0, f"the page to show the worker in {mode!r}")
        done = True
    finally:
        reports.close()
        if not done:  # leave the shared fleet as the other tests expect it: fully revised
            with contextlib.suppress(Exception):
                choose(page, "Revision mode", "full")


def test_pause_stops_motion_and_resume_restarts_it(fleet, page):
    _, _, session, _ = fleet
    states = Recorder(session, contract.ALL_STATES)
    resumed = False
    try:
        page.get_by_role("button", name="Pause").click()
        wait_for(lambda: len(s := latest_states(states)) == VEHICLES and all(m.get("paused")
                                                                              for m in s.values()),
                 5.0, "every vehicle to report paused")
        t0 = time.time()
        time.sleep(1.0)  # the measured window: nobody moves while paused
        for vid, rows in states.by_vehicle().items():
            pts = np.array([(m["x_m"], m["y_m"]) for t, m in rows if t > t0])
            assert len(pts) > 10, f"{vid}: no states while paused"
            assert np.ptp(pts, axis=0).max() < 1e-6, f"{vid} moved while paused"
        page.get_by_role("button", name="Resume").click()
        resumed = True
        t1 = time.time()

        def moving() -> bool:
            for rows in states.by_vehicle().values():
                pts = np.array([(m["x_m"], m["y_m"]) for t, m in rows if t > t1])
                if len(pts) > 2 and np.hypot(*(pts[-1] - pts[0])) > 0.02:
                    return True
            return False
        wait_for(moving, 5.0, "vehicles to move again after Resume")
    finally:
        states.close()
        if not resumed:  # leave the shared fleet running for the other tests
            with contextlib.suppress(Exception):
                page.get_by_role("button", name="Resume").click(timeout=10_000)


def test_disturbance_trigger_makes_the_chosen_vehicle_brake(fleet, page):
    _, _, session, _ = fleet
    states = Recorder(session, contract.ALL_STATES)
    controls = Recorder(session, contract.key_sim_control())
    try:
        # A moving vehicle, not braking already, with the most room behind it: the revision answers for
        # every obstacle, so with a follower close behind it may (rightly) soften a hard brake.
        def candidate():
            s = latest_states(states)

            def room_behind(vid: str) -> float:
                m = s[vid]
                c, sn = math.cos(m["yaw_rad"]), math.sin(m["yaw_rad"])
                behind = [math.hypot(o["x_m"] - m["x_m"], o["y_m"] - m["y_m"]) for k, o in s.items()
                          if k != vid and c * (o["x_m"] - m["x_m"]) + sn * (o["y_m"] - m["y_m"]) < 0]
                return min(behind, default=math.inf)
            ok = [(room_behind(vid), vid) for vid, m in s.items() if m["speed_mps"] > 0.3
                  and m.get("accel_mps2", 0.0) > -0.5 and not m.get("disturbance")]
            return max(ok)[1] if ok else None
        vid = wait_for(candidate, 15.0, "a vehicle driving at > 0.3 m/s")
        choose(page, "Vehicle", vid)
        choose(page, "Disturbance", "brake")
        speed_before = latest_states(states)[vid]["speed_mps"]
        t_click = time.time()
        page.get_by_role("button", name="Trigger disturbance").click()
        msg = wait_for(lambda: next((m for t, _, m in controls.snapshot() if t > t_click), None), 3.0,
                       "the disturbance message on Zenoh")
        assert msg["command"] == "disturb" and msg["vehicle"] == vid and msg["kind"] == "brake"

        def braked():
            rows = [m for t, m in states.by_vehicle().get(vid, []) if t > t_click]
            return rows if rows and min(m["speed_mps"] for m in rows) < 0.5 * speed_before else None
        rows = wait_for(braked, 4.0, f"{vid} to brake below half of {speed_before:.2f} m/s")
        assert any(m.get("disturbance") == "brake" for m in rows)
    finally:
        states.close()
        controls.close()


def test_display_keeps_updating(fleet, page):
    """The browser keeps receiving scene updates at >= 10 Hz (websocket frames), and the page says so."""
    frames = page.ws_frames  # type: ignore[attr-defined]
    t0 = time.time()
    page.wait_for_timeout(3000)  # (playwright delivers its events only while it is called)
    n = sum(1 for t in frames if t > t0)
    assert n / 3.0 >= 10.0, f"only {n / 3.0:.1f} websocket frames/s"
    text = page.get_by_text(re.compile(r"\d+\.\d Hz, \d+\.\d ms/frame")).first.inner_text()
    assert float(text.split()[0]) >= 10.0, text


def test_save_replay_writes_a_self_contained_html_that_plays_offline(fleet, page):
    page.get_by_label("Seconds", exact=True).fill("3")
    page.get_by_label("Seconds", exact=True).press("Enter")
    page.get_by_role("button", name="Save replay").click()
    found = wait_for(lambda: re.search(r"saved (/\S+\.html)", page.inner_text("body")), 30.0, "replay saved")
    path = Path(found.group(1))
    html = path.read_text()
    assert "window.__VISER_EMBED_DATA__" in html and len(html) > 100_000
    # Offline playback: the file alone, no server, renders the fleet.
    replay = page.context.new_page()
    try:
        replay.goto(path.as_uri(), wait_until="domcontentloaded")
        replay.wait_for_selector("canvas", state="attached")

        # The replay plays once it paints steadily (cheap to ask, unlike a screenshot of a software-WebGL
        # page); it used to sleep 4 s for that. Then screenshots, a few, until the fleet's colours show.
        warm_up(replay, 10.0)
        for _attempt in range(4):
            close_notification(replay)
            img = screenshot(replay, "dashboard-replay.png")
            if sum(color_pixels(img, c) for c in STATUS_COLORS_RGB.values()) >= 40:
                break
            time.sleep(1.0)
    finally:
        replay.close()
    counts = {s: color_pixels(img, c) for s, c in STATUS_COLORS_RGB.items()}
    assert sum(counts.values()) >= 40, f"no vehicle colours in the replay: {counts}"
