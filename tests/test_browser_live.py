"""The real `margsuit run` in headless Chromium: the live avatar moves, heading reset reaches the pose service."""

from __future__ import annotations

import io
import pathlib
import signal
import subprocess
import threading
import time

import numpy as np
import pytest
from PIL import Image
from playwright.sync_api import sync_playwright

from conftest import margsuit_command
from conftest_browser import CHROMIUM_ARGS, wait_until
from margsuit.server.transport import bus, messages
from margsuit.server.transport.messages import CalibrationRecord

pytestmark = [pytest.mark.browser, pytest.mark.slow]

ARTIFACTS = pathlib.Path(__file__).resolve().parents[1] / "artifacts"


def test_live_run_in_the_browser(endpoint, http_port):
    run = subprocess.Popen(
        margsuit_command("run", "--port", str(http_port), "--listen", endpoint, "--duration", "90"),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    output: list[str] = []
    threading.Thread(target=lambda: output.extend(run.stdout), daemon=True).start()
    records: list[CalibrationRecord] = []
    try:
        wait_until(lambda: any("viewer on" in line for line in output), 40.0, "the viewer to start")
        with bus.open_session(connect=[endpoint]) as session, sync_playwright() as playwright:
            subscriber = session.declare_subscriber(
                bus.calibration_key("suit0"),
                lambda sample: records.append(messages.decode(CalibrationRecord, sample.payload.to_bytes())),
            )
            browser = playwright.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": 800, "height": 500})
            page.goto(f"http://127.0.0.1:{http_port}")
            page.wait_for_function(
                "() => window.__viserMutable && Object.keys(window.__viserMutable.nodeRefFromName)"
                ".some(n => n.endsWith('/suit0/hand_l/shape'))",
                timeout=40_000,
            )
            # The simulated wearer moves after the N-pose: the avatar changes between two frames.
            wait_until(lambda: any("calibrated" in line for line in output), 30.0, "the start-up calibration")
            first = np.asarray(Image.open(io.BytesIO(page.screenshot())).convert("L"), dtype=float)
            time.sleep(1.0)
            second_png = page.screenshot()
            second = np.asarray(Image.open(io.BytesIO(second_png)).convert("L"), dtype=float)
            ARTIFACTS.mkdir(exist_ok=True)
            (ARTIFACTS / "live_run.png").write_bytes(second_png)
            changed = np.abs(first - second) > 25
            assert changed.mean() > 0.001, "the live avatar did not move between two screenshots"
            start_up = len(records)
            page.get_by_role("button", name="Heading reset", exact=True).click()
            wait_until(lambda: any(r.method == "heading_reset" for r in records[start_up:]), 20.0,
                       "the pose service to apply the heading reset")
            browser.close()
            subscriber.undeclare()
    finally:
        run.send_signal(signal.SIGINT)
        run.wait(timeout=30)
    assert run.returncode == 0, "".join(output)[-3000:]
    assert any(r.method == "npose" for r in records) or any("calibrated (npose)" in line for line in output)
