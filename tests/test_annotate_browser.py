"""The web page of `soma annotate --serve` in a real headless Chromium (Playwright): outlines drawn, the
missing marker listed, zoom and pan, four corners clicked on two UV islands, undo/redo, a validation
error shown, Finish; the file written holds the clicked corners within 1 px of the truth.

Needs Debian's chromium (`apt-get install -y chromium`) and the `playwright` Python package; skipped
with the reason when either is missing. Playwright's own browser download is not used.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from browser import CHROMIUM, CHROMIUM_ARGS, sync_playwright  # noqa: E402  (skips without Chromium)

from test_annotate import SPLIT_CORNERS, SPLIT_ID, WHOLE, make_subject, start_serving, whole_corners  # noqa: E402


def canvas_pixel_max(page, x: float, y: float, radius: int = 2) -> list[int]:
    """The brightest RGB (per channel maximum) of the canvas around atlas pixel (x, y)."""
    return page.evaluate("""([x, y, radius]) => {
        const canvas = document.getElementById("atlas-canvas");
        const rect = canvas.getBoundingClientRect();
        const ratio = window.devicePixelRatio || 1;
        const p = window.annotator.atlasToScreen(x, y);
        const cx = Math.round((p.x - rect.left) * ratio), cy = Math.round((p.y - rect.top) * ratio);
        const data = canvas.getContext("2d").getImageData(cx - radius, cy - radius, 2 * radius + 1, 2 * radius + 1).data;
        const best = [0, 0, 0];
        for (let i = 0; i < data.length; i += 4) {
            // the pixel most like the outline colour: green high, red low
            if (data[i + 1] - data[i] > best[1] - best[0]) { best[0] = data[i]; best[1] = data[i + 1]; best[2] = data[i + 2]; }
        }
        return best;
    }""", [x, y, radius])


def bring_into_view(page, x: float, y: float) -> dict:
    """Pan by dragging (as a user would) until atlas point (x, y) is well inside the canvas; its screen point."""
    box = page.locator("#atlas-canvas").bounding_box()
    point = page.evaluate("([x, y]) => window.annotator.atlasToScreen(x, y)", [x, y])
    margin = 60
    inside = (box["x"] + margin < point["x"] < box["x"] + box["width"] - margin
              and box["y"] + margin < point["y"] < box["y"] + box["height"] - margin)
    if not inside:
        centre_x, centre_y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
        page.mouse.move(centre_x, centre_y)
        page.mouse.down()
        page.mouse.move(centre_x + (centre_x - point["x"]), centre_y + (centre_y - point["y"]), steps=8)
        page.mouse.up()
        point = page.evaluate("([x, y]) => window.annotator.atlasToScreen(x, y)", [x, y])
        assert abs(point["x"] - centre_x) < 1 and abs(point["y"] - centre_y) < 1, point
    return point


def corners_given(page) -> list:
    annotations = page.evaluate("window.annotator.annotations")
    return annotations[0]["corners"] if annotations else []


def test_annotate_page_end_to_end(tmp_path):
    import cv2

    subject = make_subject(tmp_path)
    out = tmp_path / "browser.annotation.json"
    process, url = start_serving(subject, out)
    try:
        with sync_playwright() as playwright:
            browser = playwright.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True)
            try:
                page = browser.new_page(viewport={"width": 1280, "height": 800}, device_scale_factor=1)
                console_errors = []
                page.on("console", lambda m: console_errors.append(m.text) if m.type == "error" else None)
                page.on("pageerror", lambda e: console_errors.append(str(e)))
                page.goto(url)
                page.wait_for_function("() => window.annotator && window.annotator.ready", timeout=20000)

                # detected outlines are drawn (and really on the canvas: the outline's green on marker 7's top edge)
                drawn = page.evaluate("window.annotator.drawn")
                assert sorted(drawn["detected"]) == ["42/0", "7/0", "99/0"]
                assert drawn["unassigned"] == [12]
                column, row = WHOLE[7]
                red, green, blue = canvas_pixel_max(page, column + 42 - 0.5, row - 0.5)
                assert green > 150 and red < 100, (red, green, blue)
                page.uncheck("#show-detected")
                red, green, _ = canvas_pixel_max(page, column + 42 - 0.5, row - 0.5)
                assert green - red < 50
                page.check("#show-detected")

                # the split marker is listed missing (with the undrawn 500/0 and the repeated 12/0, 12/1)
                missing = page.locator("#missing-list button").all_inner_texts()
                assert sorted(missing) == ["12/0", "12/1", "300/0", "500/0"]

                # zoom: the wheel and the buttons
                scale_fit = page.evaluate("window.annotator.view.scale")
                box = page.locator("#atlas-canvas").bounding_box()
                page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
                page.mouse.wheel(0, -300)
                page.wait_for_function("(s) => window.annotator.view.scale > s", arg=scale_fit * 1.3)
                for _ in range(3):
                    page.click("#zoom-in")
                scale = page.evaluate("window.annotator.view.scale")
                assert scale > 2.5 * scale_fit and scale > 3.0, (scale, scale_fit)

                # pick the marker, click its four corners (TL, BL on island A; TR, BR on island B, 164 px apart)
                page.click(f'#missing-list button[data-id="{SPLIT_ID}"][data-instance="0"]')
                for index, (x, y) in enumerate(SPLIT_CORNERS.tolist()):
                    point = bring_into_view(page, x, y)
                    page.mouse.click(point["x"], point["y"])
                    corners = corners_given(page)
                    assert sum(c is not None for c in corners) == index + 1
                    assert np.abs(np.array(corners[index]) - [x, y]).max() < 0.5, (index, corners[index], (x, y))
                assert page.locator("#manual-list li").first.get_attribute("data-corners") == "4"
                clicked = np.array(corners_given(page))

                # undo the last click, a save now is refused and the error shown, redo restores the click
                page.click("#undo")
                assert corners_given(page)[3] is None
                page.click("#save")
                page.wait_for_function("() => document.getElementById('errors').textContent.includes('300/0 has 3 corners')")
                assert not out.exists()
                page.click("#redo")
                np.testing.assert_array_equal(np.array(corners_given(page)), clicked)
                # undo again and click the corner anew
                page.click("#undo")
                point = bring_into_view(page, *SPLIT_CORNERS[3])
                page.mouse.click(point["x"], point["y"])
                assert np.abs(np.array(corners_given(page)) - SPLIT_CORNERS).max() < 0.5

                # the read of 12 (printed twice on the suit) is given to 12/1 by hand
                page.click('#missing-list button[data-id="12"][data-instance="1"]')
                page.click("#unassigned-list button.use")
                (read,) = [a for a in page.evaluate("window.annotator.annotations") if a["id"] == 12]
                assert read["instance"] == 1
                assert np.abs(np.array(read["corners"]) - whole_corners(*WHOLE[12])).max() < 0.3

                page.click("#zoom-fit")
                shot = tmp_path / "annotate.png"
                page.screenshot(path=str(shot))
                image = cv2.imread(str(shot))
                assert image is not None and image.shape[:2] == (800, 1280)
                assert image.std() > 20 and len(np.unique(image.reshape(-1, 3), axis=0)) > 50

                page.click("#finish")
                page.wait_for_function("() => window.annotator.finished", timeout=20000)
                assert "has stopped" in page.locator("#message").inner_text()
                # the one refused save is the only failed request
                assert [e for e in console_errors if "422" not in e] == [], console_errors
            finally:
                browser.close()
        stdout, stderr = process.communicate(timeout=30)
    finally:
        process.kill()
    assert process.returncode == 0, stderr
    manifest = json.loads(stdout)
    assert (manifest["detected"], manifest["manual"], manifest["missing"]) == (3, 2, 2)
    document = json.loads(out.read_text())
    (marker,) = [m for m in document["markers"] if m["id"] == SPLIT_ID]
    assert marker["source"] == "manual" and marker["instance"] == 0
    assert np.abs(np.array(marker["corners"]) - SPLIT_CORNERS).max() < 1.0
    assert {(m["id"], m["instance"]) for m in document["missing"]} == {(500, 0), (12, 0)}
