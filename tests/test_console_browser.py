"""The console in a real browser: Debian's Chromium driven by Playwright, against a real simulator and
daemon (docs/console.md). Slow: run with `pytest -m slow tests/test_console_browser.py`.

Set CONSOLE_SCREENSHOTS=DIR to save the screenshots docs/console.md shows.
"""

from __future__ import annotations

import http.server
import os
import shutil
import threading
from pathlib import Path

import pytest

from console_helpers import Rig, base_url, free_port

pytestmark = pytest.mark.slow
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
SHOTS = os.environ.get("CONSOLE_SCREENSHOTS")


@pytest.fixture(scope="module")
def browser():
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is in the browser extra")
    if not Path(CHROMIUM).exists():
        pytest.skip("Debian's chromium is not installed (.ci/run installs it)")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        yield b
        b.close()


@pytest.fixture
def rig(tmp_path):
    r = Rig(tmp_path)
    try:
        yield r
    finally:
        r.close()


def expect(locator):
    from playwright.sync_api import expect as _expect  # polls in Playwright's own world: the page's CSP forbids eval
    return _expect(locator)


def _shot(page, name: str) -> None:
    if SHOTS:
        Path(SHOTS).mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(Path(SHOTS) / f"{name}.png"), full_page=True)


def _state(page, state: str, timeout_s: float = 20.0) -> None:
    page.wait_for_selector(f'#banner[data-state="{state}"]', timeout=timeout_s * 1000)


def test_the_page_follows_the_daemon_arms_stops_refuses_survives_a_restart_and_opens_a_report(browser, rig):
    rig.start_daemon()
    url = rig.start_console()
    page = browser.new_page(viewport={"width": 1280, "height": 1000})
    page.goto(url)
    _state(page, "DISARMED")
    expect(page.locator("#links")).to_contain_text("daemon: arm link")
    _shot(page, "console-disarmed")

    # ARM: the daemon's verdict, ACCEPTED, and the banner turns ACTIVE
    page.click("#arm")
    _state(page, "ACTIVE")
    page.wait_for_selector("#command-result.accepted")
    assert "ARM accepted" in page.text_content("#command-result")
    page.wait_for_timeout(500)
    _shot(page, "console-active")
    assert page.evaluate("document.getElementById('arm3d').width") > 0
    if SHOTS:   # the arm in 3D, drawn on the canvas from the joint positions
        page.locator("#arm-panel").screenshot(path=str(Path(SHOTS) / "console-arm3d.png"))

    # STOP: always there, obeyed
    page.click("#stop")
    _state(page, "DISARMED")
    expect(page.locator("#command-result")).to_contain_text("STOP accepted")
    assert "disarmed" in page.text_content("#reason")

    # armed again, then the controller goes silent: FAULT, with the daemon's reason
    page.click("#arm")
    _state(page, "ACTIVE")
    rig.stop_sim()
    _state(page, "FAULT")
    fault_reason = page.text_content("#reason")
    assert fault_reason.strip() and "refused" not in fault_reason, fault_reason  # why it faulted
    # ARM in FAULT with the controller gone: refused, the daemon's reason on the page
    page.click("#arm")
    page.wait_for_selector("#command-result.refused", timeout=10000)
    result = page.text_content("#command-result")
    assert "ARM refused: TEMPORARILY_REJECTED" in result and "refused" in result.split("—", 1)[1], result
    _state(page, "FAULT")
    # the refusal does not hide why the rig faulted: the cause still leads the reason (an ALARM about
    # the silent controller may be appended by then; that is the daemon saying more, not replacing it)
    reason_now = page.text_content("#reason")
    assert reason_now.startswith(fault_reason.split("  —  ")[0]) and "refused" not in reason_now, reason_now
    _shot(page, "console-fault")

    # the daemon stops: the page says disconnected; a new daemon: the page follows it again
    rig.stop_daemon()
    _state(page, "DISCONNECTED")
    assert "no live feed" in page.text_content("#reason")
    assert page.is_enabled("#stop") and not page.is_enabled("#arm")
    _shot(page, "console-disconnected")
    rig.start_daemon()
    _state(page, "DISARMED", timeout_s=30)

    # the first session's recording and its analyze report
    page.reload()  # the list as a person gets it: the page opened anew
    page.wait_for_selector("#recordings button.link")
    page.click("#recordings tbody tr:last-child button.link")  # the oldest: the first, finished session
    page.wait_for_selector("#report-text", timeout=60000)
    text = page.text_content("#report-text")
    assert "ticks" in text and "FAULT" in text, text[:2000]
    page.wait_for_selector("#report img")
    assert page.evaluate("[...document.querySelectorAll('#report img')].every(i => i.complete && i.naturalWidth > 0)")
    if SHOTS:
        page.locator("#recordings-panel").screenshot(path=str(Path(SHOTS) / "console-report.png"))
    page.close()


def test_the_page_redraws_only_what_changed(browser, rig):
    """An update that changes nothing changes nothing on the page, and a moved joint moves its row's marks
    in place: the browser shares the rig PC's CPUs with the control loop, and rebuilding every panel 10
    times a second was a repaint of the whole page each time (docs/console.md, "Loop timing")."""
    rig.start_daemon()
    url = rig.start_console()
    page = browser.new_page(viewport={"width": 1280, "height": 1000})
    page.goto(url)
    _state(page, "DISARMED")
    page.wait_for_selector("#joints .row")
    # the same snapshot twice (synchronously, so no update from the console comes between): the second
    # render makes no DOM mutation at all
    mutations = page.evaluate("""() => {
      render(last);
      const obs = new MutationObserver(() => {});
      obs.observe(document.body, { subtree: true, childList: true, attributes: true, characterData: true });
      render(last);
      const records = obs.takeRecords(); obs.disconnect();
      return records.map((m) => `${m.type} ${m.target.id || m.target.className || m.target.nodeName} ${m.attributeName || ""}`);
    }""")
    assert mutations == [], mutations
    # new transducer counts while the calibration is idle: its panel is not redrawn (it was, 10 times a
    # second: half the page's CPU; the console now leaves them out then, and the page does not look)
    idle = page.evaluate("""() => {
      const s = structuredClone(last);
      s.calibration.live = { raw: [31000, 32000, 33000, 0], channels: [] };
      const obs = new MutationObserver(() => {});
      obs.observe(document.getElementById("calibration-panel"), { subtree: true, childList: true, attributes: true, characterData: true });
      render(s);
      const n = obs.takeRecords().length; obs.disconnect();
      return { phase: s.calibration.phase, mutations: n };
    }""")
    assert idle == {"phase": "idle", "mutations": 0}, idle
    # joint 1 moved: its mark moves within the same row; no row is rebuilt, the others do not change
    moved = page.evaluate("""() => {
      const rows = [...document.querySelectorAll("#joints .row")];
      const s = structuredClone(last);
      const [lo, hi] = s.limits[0];
      s.joints[0] = lo + 0.75 * (hi - lo);
      const obs = new MutationObserver(() => {});
      obs.observe(document.getElementById("joints"), { subtree: true, childList: true, attributes: true, characterData: true });
      render(s);
      const records = obs.takeRecords();
      render(s);   // and drawn again unchanged: nothing (a style the browser writes back differently would be set anew)
      const again = obs.takeRecords().length; obs.disconnect();
      const now = [...document.querySelectorAll("#joints .row")];
      return { same_rows: rows.length === now.length && rows.every((r, i) => r === now[i]),
               outside_row_0: records.filter((m) => !rows[0].contains(m.target)).length,
               mark_left: rows[0].querySelector(".mark").style.left, again };
    }""")
    assert moved == {"same_rows": True, "outside_row_0": 0, "mark_left": "75%", "again": 0}, moved
    page.close()


def test_the_calibration_steps_complete_against_the_calibration_scenario_and_write_on_confirmation(browser, rig):
    import tomllib

    url = rig.start_console()
    page = browser.new_page(viewport={"width": 1280, "height": 1000})
    page.goto(url)
    _state(page, "DISCONNECTED")
    # started before the daemon: the steps wait for the first sample, then run back to back (the
    # scenario's clock starts when the daemon is first heard, as with `calibrate --yes`)
    page.click("#cal-auto")
    page.wait_for_selector('#cal-phase[data-phase="waiting"]')
    rig.start_daemon(scenario="calibration")
    page.wait_for_selector('#cal-phase[data-phase="recording"]', timeout=30000)
    expect(page.locator("#cal-prompt")).to_contain_text("Move the u1 source", timeout=10000)
    assert page.locator("#cal-live .row").count() == 1   # the live span of the channel being moved
    page.wait_for_timeout(1500)   # into the sweep: the span shows
    _shot(page, "console-calibration-step")
    page.wait_for_selector('#cal-phase[data-phase="done"]', timeout=30000)
    assert page.get_attribute("#banner", "data-state") == "DISARMED"   # the rig never armed
    rows = page.locator("#cal-results tbody tr")
    assert rows.count() == 3 and all(rows.nth(k).locator("td").last.text_content() == "ok" for k in range(3))
    shown = tomllib.loads(page.text_content("#cal-mapping"))["synergy"]["mapping"]
    for ch in ("ch0", "ch1", "ch2"):   # the simulator's raw = 32768 + u * 16384, sigma ~49 counts
        assert abs(shown[ch]["neutral"] - 32768) < 20, shown
        assert abs(shown[ch]["full_scale"] / 16384 - 1) < 0.03, shown
        assert 100 < shown[ch]["deadband"] < 320, shown
    before = rig.config.read_text()
    page.click("#cal-write")   # the first click only asks
    page.wait_for_timeout(300)
    assert rig.config.read_text() == before
    if SHOTS:   # the panel from the whole page: an element shot would have the sticky header over it
        page.evaluate("window.scrollTo(0, 0)")
        page.screenshot(path=str(Path(SHOTS) / "console-calibration.png"), full_page=True,
                        clip=page.locator("#calibration-panel").bounding_box())
    page.click("#cal-confirm")
    page.wait_for_selector('#cal-phase[data-phase="written"]')
    assert (rig.config.parent / (rig.config.name + ".bak")).read_text() == before
    written = tomllib.loads(rig.config.read_text())["synergy"]["mapping"]
    assert all(written[ch]["neutral"] == shown[ch]["neutral"] for ch in ("ch0", "ch1", "ch2"))
    page.close()


class _Evil(http.server.BaseHTTPRequestHandler):
    """Another site open in the same browser, whose script tries to arm through the console."""
    target = ""

    def log_message(self, *a):
        pass

    def do_GET(self):
        body = f"""<!doctype html><script>
        window.results = [];
        for (const path of ['/api/arm', '/api/stop']) {{
          fetch('{self.target}' + path, {{method: 'POST', mode: 'no-cors'}}).then(r => results.push('sent')).catch(e => results.push('error'));
          fetch('{self.target}' + path, {{method: 'POST', headers: {{'X-Console-Token': 'guess'}}}})
            .then(r => results.push(r.status)).catch(e => results.push('blocked'));
        }}
        </script>""".encode()
        self.send_response(200)
        self.send_header("Content-Type", "text/html")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)


def test_another_page_in_the_browser_cannot_arm_through_the_console(browser, rig):
    rig.start_daemon()
    url = rig.start_console()
    _Evil.target = base_url(url)
    evil = http.server.ThreadingHTTPServer(("127.0.0.1", free_port()), _Evil)
    threading.Thread(target=evil.serve_forever, daemon=True).start()
    try:
        own = browser.new_page()
        own.goto(url)
        _state(own, "DISARMED")
        page = browser.new_page()
        page.goto(f"http://127.0.0.1:{evil.server_address[1]}/")
        page.wait_for_function("window.results.length === 4", timeout=10000)
        page.wait_for_timeout(1500)
        # the daemon heard no command from the console, and the console refused every request
        assert own.get_attribute("#banner", "data-state") == "DISARMED"
        assert "-> ACTIVE" not in rig.daemon.log and "armed by" not in rig.daemon.log
        log = (rig.tmp / "console.log").read_text()
        # refused twice over: the other site's requests carry no access-key cookie (SameSite=Strict), nor
        # the page's token
        assert log.count("request refused: no access key") >= 2, log[-2000:]
    finally:
        evil.shutdown()
