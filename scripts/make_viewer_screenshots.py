"""Write the README's map viewer pictures (``docs/images/viewer-frame.jpg``, ``viewer-scene.jpg``).

    .venv/bin/superfusion simulate --dataroot /tmp/vw_data --scenes 1 --samples 4
    .venv/bin/superfusion predict --dataroot /tmp/vw_data --model models/superfusion-long.onnx --out /tmp/vw_out --stitch
    .venv/bin/python scripts/make_viewer_screenshots.py /tmp/vw_out

Starts ``superfusion serve`` (the example frame sent to the served model: viewer-frame)
and ``superfusion view OUT`` (the stitched scene map with its GT and scores: viewer-scene)
on loopback ports and photographs the page in headless Chromium (Playwright, as
tests/test_viewer.py drives it) at 1400 x 940 CSS pixels, written 1100 pixels wide.
"""
from __future__ import annotations

import argparse
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(url: str, proc: subprocess.Popen, timeout: float = 180) -> None:
    import httpx

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"{proc.args} exited with {proc.returncode}")
        try:
            if httpx.get(url, timeout=2).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.3)
    raise SystemExit(f"{url} did not answer in {timeout:.0f} s")


def _save_jpeg(png: bytes, path: Path, width: int, quality: int) -> None:
    import cv2
    import numpy as np

    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise SystemExit(f"{path.name}: the browser's screenshot is not a decodable PNG")
    h = round(img.shape[0] * width / img.shape[1])
    img = cv2.resize(img, (width, h), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    path.write_bytes(buf.tobytes())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    ap.add_argument("out", help="a `superfusion predict --stitch` output folder")
    ap.add_argument("--model", default=str(ROOT / "models" / "superfusion-long.onnx"))
    ap.add_argument("--images", default=str(ROOT / "docs" / "images"), help="where the pictures go")
    ap.add_argument("--width", type=int, default=1100, help="picture width in pixels (the page is 1400 wide)")
    ap.add_argument("--quality", type=int, default=82, help="JPEG quality")
    args = ap.parse_args(argv)
    out = Path(args.out)
    if not (out / "stitched").is_dir():
        raise SystemExit(f"out: expected a `superfusion predict --stitch` output folder, {out} has no stitched/")
    exe = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
    if not exe:
        raise SystemExit("headless Chromium is needed (Debian: apt-get install chromium)")
    from playwright.sync_api import sync_playwright

    images = Path(args.images)
    images.mkdir(parents=True, exist_ok=True)
    sport, vport = _free_port(), _free_port()
    cli = [sys.executable, "-m", "superfusion.cli.main"]
    procs = [subprocess.Popen([*cli, "serve", "--model", args.model, "--threads", "2", "--log-level", "warning",
                               "--port", str(sport)], stdout=subprocess.DEVNULL),
             subprocess.Popen([*cli, "view", str(out), "--port", str(vport)], stdout=subprocess.DEVNULL)]
    try:
        _wait(f"http://127.0.0.1:{sport}/readyz", procs[0])
        _wait(f"http://127.0.0.1:{vport}/api/batch", procs[1])
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=exe, args=["--no-sandbox"])
            page = browser.new_page(viewport={"width": 1400, "height": 940})
            page.goto(f"http://127.0.0.1:{sport}/viewer/")
            page.wait_for_selector("body[data-ready='1']", timeout=60_000)
            page.click("#btn-example")
            page.wait_for_function("document.getElementById('status').textContent.startsWith('example frame')",
                                   timeout=120_000)
            page.wait_for_timeout(300)
            frame = images / "viewer-frame.jpg"
            _save_jpeg(page.screenshot(), frame, args.width, args.quality)
            page.goto(f"http://127.0.0.1:{vport}/viewer/")
            page.wait_for_selector("body[data-ready='1']", timeout=60_000)
            page.wait_for_timeout(300)
            scene = images / "viewer-scene.jpg"
            _save_jpeg(page.screenshot(full_page=True), scene, args.width, args.quality)  # all of the table
            browser.close()
        for f in (frame, scene):
            print(f"wrote {f} ({f.stat().st_size / 1024:.0f} KB)")
    finally:
        for proc in procs:
            proc.terminate()
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
    return 0


if __name__ == "__main__":
    sys.exit(main())
