"""The live page in a real browser: headless Chromium (Debian's) driven by selenium.

A real ``mavroute serve --http`` runs as a subprocess; simulated UAVs (a thread sending each
one's GLOBAL_POSITION_INT and QUEUE_STATUS every half second, as tests/fakes.py places them)
feed it over UDP. The page must draw the flow's path with the expected node ids, and after an
attack notice (``mavroute notice``) the drawn path must change and the attacked UAV be marked.

Chromium and its driver come from Debian's packages (``.ci/run`` installs ``chromium`` and
``chromium-driver``); selenium is given both paths and never downloads anything
(``SE_OFFLINE``). Without them the test is skipped with the reason. With
``MAVROUTE_SCREENSHOT=PATH`` the screenshot taken during the attack is also saved there
(docs/figures/live-view.png is made so).
"""

import os
import shutil
import socket
import subprocess
import sys
import threading

import pytest

from fakes import FRAME, LAYOUT, QUEUES, optimum, start_serve_http
from mavroute.link.codec import Codec
from mavroute.link.events import PositionReport, QueueReport

CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"
WAIT_S = 60  # generous: two loaded cores, a browser and a service
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-dev-shm-usage", "--window-size=1400,1000"]

pytestmark = [
    pytest.mark.loopback,
    pytest.mark.skipif(not (os.path.exists(CHROMIUM) and os.path.exists(CHROMEDRIVER)),
                       reason="Debian's chromium and chromium-driver are not installed "
                              "(apt-get install chromium chromium-driver; .ci/run does)"),
]


class Swarm(threading.Thread):
    """The UAVs of tests/fakes.py LAYOUT, reporting every ``period_s`` from one socket."""

    def __init__(self, address, period_s=0.5):
        super().__init__(daemon=True)
        self.address, self.period_s = address, period_s
        self.silent: set[int] = set()
        self.stop = threading.Event()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.codecs = {s: Codec(s, 1) for s in LAYOUT}

    def run(self):
        while not self.stop.is_set():
            for sysid, xyz in LAYOUT.items():
                if sysid in self.silent:
                    continue
                c = self.codecs[sysid]
                lat, lon, alt = FRAME.to_geodetic(*xyz)
                data = c.encode(PositionReport(sysid, 1, 0, lat, lon, alt)) + \
                    c.encode(QueueReport(sysid, 1, QUEUES[sysid], 512))
                self.sock.sendto(data, self.address)
            self.stop.wait(self.period_s)
        self.sock.close()


def start_serve():
    proc, udp, http = start_serve_http("--flow", "1:5", "--flow", "7:4", "--node-timeout", "4",
                                       "--status", "0")
    return proc, udp, http + "/"


@pytest.fixture
def browser(tmp_path):
    pytest.importorskip("selenium", reason="selenium is in the test extra: "
                                           "pip install -e '.[test]'")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    os.environ["SE_OFFLINE"] = "true"  # never let selenium-manager fetch a driver
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in FLAGS + [f"--user-data-dir={tmp_path / 'profile'}"]:
        options.add_argument(flag)
    driver = webdriver.Chrome(service=Service(executable_path=CHROMEDRIVER), options=options)
    driver.set_page_load_timeout(WAIT_S)
    yield driver
    driver.quit()


def drawn_path(driver, flow):
    """The node ids of the flow's drawn polyline in the top view, or None."""
    from selenium.common.exceptions import NoSuchElementException, StaleElementReferenceException

    try:
        value = driver.find_element("id", f"top-flow-{flow}").get_attribute("data-path")
    except (NoSuchElementException, StaleElementReferenceException):
        return None
    return [int(v) for v in value.split(",")] if value else None


def node_classes(driver, sysid):
    from selenium.common.exceptions import NoSuchElementException, StaleElementReferenceException

    try:
        return driver.find_element("id", f"top-node-{sysid}").get_attribute("class").split()
    except (NoSuchElementException, StaleElementReferenceException):
        return []


def test_live_page_draws_the_path_and_redraws_it_after_an_attack(browser, tmp_path):
    from selenium.webdriver.support.ui import WebDriverWait

    proc, udp, url = start_serve()
    swarm = Swarm(udp)
    swarm.start()
    try:
        wait = WebDriverWait(browser, WAIT_S, poll_frequency=0.2)
        browser.get(url)
        assert "mavroute" in browser.title
        before = optimum(1, 5)
        assert before == [1, 3, 4, 5]
        wait.until(lambda d: drawn_path(d, "1-5") == before, "the path 1-3-4-5 drawn")
        wait.until(lambda d: drawn_path(d, "7-4") == [7, 2, 4], "the path 7-2-4 drawn")
        assert len(browser.find_elements("css selector", "#top .node")) == len(LAYOUT)
        assert browser.find_elements("css selector", "#top line.link")
        assert browser.find_element("id", "conn").text == "live"  # the SSE stream is open

        notice = subprocess.run(
            [sys.executable, "-m", "mavroute.cli", "notice", "--to",
             f"udpout:{udp[0]}:{udp[1]}", "--attack", "3", "--json"],
            capture_output=True, text=True, timeout=WAIT_S)
        assert notice.returncode == 0, notice.stderr
        after = optimum(1, 5, attacked=[3])
        assert after != before and 3 not in after
        wait.until(lambda d: drawn_path(d, "1-5") == after, f"the path redrawn as {after}")
        wait.until(lambda d: "attacked" in node_classes(d, 3), "uav 3 marked attacked")
        assert "attack on 3" in browser.find_element("id", "recomputes").text
        swarm.silent.add(6)  # a fault, not an attack: uav 6 falls silent and times out
        wait.until(lambda d: "timed-out" in node_classes(d, 6), "uav 6 marked timed out")
        assert drawn_path(browser, "1-5") == after

        shot = tmp_path / "live-view.png"
        assert browser.save_screenshot(str(shot))
        assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        if os.environ.get("MAVROUTE_SCREENSHOT"):
            shutil.copyfile(shot, os.environ["MAVROUTE_SCREENSHOT"])
    finally:
        swarm.stop.set()
        proc.terminate()
        proc.wait(timeout=30)
