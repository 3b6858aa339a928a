"""Regenerates docs/dashboard.jpg: the dashboard as a proposal waits.

    python -m bench.screenshot [--out docs/dashboard.jpg]

Runs the app as `clearfield serve` does (the paper's mode), opens it in headless chromium
(WebGL through SwiftShader, software: the dashboard then offers the 3D view on a button
instead of letting it slow the feed) and takes the picture while the first proposal waits
for the surgeon's decision; prints the feed's rate as the dashboard shows it.
"""

from __future__ import annotations

import argparse
import secrets
import socket
import tempfile
import time
from pathlib import Path

import cv2
import httpx
import numpy as np

from app.web.serve import ServerThread, build
from app.web.settings import Settings

ARGS = ["--no-sandbox", "--disable-background-networking", "--disable-component-update",
        "--disable-sync", "--no-first-run", "--use-gl=swiftshader",
        "--enable-unsafe-swiftshader"]


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", type=Path, default=Path("docs/dashboard.jpg"))
    args = parser.parse_args()
    from playwright.sync_api import sync_playwright

    token = secrets.token_urlsafe(24)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        viser_port = s.getsockname()[1]
    with tempfile.TemporaryDirectory() as tmp:
        app, viser_server = build(Settings(token=token, db_path=f"{tmp}/shot.db",
                                           viser_port=viser_port, start_trial=False))
        # (the engine process holds the 3D view; viser_server is None then)
        try:
            with ServerThread(app) as server, sync_playwright() as p:
                api = httpx.Client(base_url=server.url,
                                   headers={"Authorization": f"Bearer {token}"})
                api.post("/api/trials", json={"scene": "cavity", "injection": "top-left",
                                              "seed": 1, "mode": "paper", "realtime": True})
                browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=ARGS)
                page = browser.new_page(viewport={"width": 1400, "height": 1060}, bypass_csp=True)
                page.goto(f"{server.url}/#token={token}")
                page.wait_for_selector("#approve:not([disabled])", timeout=60_000)
                # WebGL runs in software here (SwiftShader): the dashboard keeps the 3D view
                # out of the feed's way, as it would on a PC without a GPU; a few seconds
                # for the feed's rate to settle.
                time.sleep(4.0)
                print(page.locator("#feed-stats").inner_text())
                args.out.parent.mkdir(parents=True, exist_ok=True)
                png = page.screenshot(full_page=True)
                image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
                cv2.imwrite(str(args.out), image, [cv2.IMWRITE_JPEG_QUALITY, 85])
                browser.close()
        finally:
            if viser_server is not None:
                viser_server.stop()
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
