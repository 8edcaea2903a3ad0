"""The viewer screenshots of docs/scenarios.md: each scenario with static geometry, its default world
driven by cvar_bf_qp for 25 steps, drawn by the web viewer in a headless Chromium and cropped to
the world.

    python docs/scenarios/pictures.py            # needs a headless Chromium (Debian's chromium)

The browser driver is the viewer test's (tests/test_viewer.py).
"""

from __future__ import annotations

import os
import sys
import tempfile
import time

import numpy as np
import viser
from PIL import Image

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.join(ROOT, "tests"))

from test_viewer import HeadlessBrowser, find_browser, to_pixel  # noqa: E402

from marl_crowd.viewer import Session, ViewerApp  # noqa: E402

#: The scenario (with its options) and seed of each picture: a seed whose robot is still on its way
#: after STEPS steps.
PICTURES = {
    "corridor": ("corridor", 0),
    "doorway": ("doorway", 2),
    "intersection": ("intersection", 0),
    "parallel_traffic": ("parallel_traffic", 0),
    "room": ("room", 2),
    "map": ("map[file=docs/maps/office.yaml]", 0),
}
STEPS = 25
WINDOW = (1800, 900)  # wide: the world sits clear of the panel (right) and the notices (top left)
SIDE = 480  # pixels of the saved square
MARGIN = 0.4  # m of page kept around the drawn square


def picture(scenario: str, seed: int, browser: str, profile: str) -> Image.Image:
    """The viewer's picture of ``scenario`` after STEPS steps from ``seed`` (``profile``: an empty
    folder for the browser)."""
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        app = ViewerApp(server, Session("cvar_bf_qp", seed=seed, scenario=scenario))
        for _ in range(STEPS):
            app.step()
        height = server.initial_camera.position[2]
        half = app.session.view_size / 2 + MARGIN
        (left, top), (right, bottom) = to_pixel(np.array([[-half, half], [half, -half]]), height, WINDOW)
        wall = to_pixel(app.session.segments[:1].mean(axis=1), height, WINDOW)[0]
        chromium = HeadlessBrowser(browser, profile, WINDOW)
        try:
            chromium.call("Page.navigate", url=f"http://127.0.0.1:{server.get_port()}")
            shot = os.path.join(profile, "page.png")
            chromium.wait_for(lambda image: image[wall[1], wall[0]].max() < 110, shot)  # a wall is drawn
            time.sleep(2.0)  # and the rest of the scene, sent with it
            image = chromium.screenshot(shot)
        finally:
            chromium.close()
    finally:
        server.stop()
    cropped = Image.fromarray(image.astype(np.uint8)).crop((left, top, right, bottom))
    return cropped.resize((SIDE, SIDE), Image.LANCZOS)


def main() -> None:
    """Write docs/scenarios/<name>.png for each picture of PICTURES."""
    browser = find_browser()
    if browser is None:
        sys.exit("no headless Chromium found (tests/test_viewer.py's BROWSERS)")
    os.chdir(ROOT)  # the map's file name is relative to the checkout
    out = os.path.join(ROOT, "docs", "scenarios")
    for name, (scenario, seed) in PICTURES.items():
        path = os.path.join(out, f"{name}.png")
        with tempfile.TemporaryDirectory() as profile:
            image = picture(scenario, seed, browser, profile)
        image.quantize(colors=128).save(path, optimize=True)
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
