"""Regenerate the README's screenshots: the dp3-collect browser view and the dp3-view dataset viewer, rendered by
headless Chromium (SwiftShader WebGL) from the real servers.

Run: python bench/screenshots.py  (needs Debian's chromium; writes bench/screenshots/*.png)
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))
BIN = Path(sys.executable).parent


def main() -> None:
    from PIL import Image

    from cdp import Browser
    from dp3_toolkit.viewer.cli import serve

    tmp = Path(tempfile.mkdtemp(prefix="dp3shots-"))
    data = tmp / "lift.zarr"
    subprocess.run([str(BIN / "dp3-collect"), "--source", "scripted", "--episodes", "3", "--out", str(data),
                    "--no-mcap", "--rgb"], check=True, capture_output=True)
    server, viewer, url = serve(str(data), port=8491)
    viewer.point_size.value = 0.012
    viewer._set_point_size()
    viewer.show_frame(20)
    b = Browser(1400, 900)
    b.open(url, wait=10)
    Image.fromarray(b.screenshot()).save(HERE / "screenshots" / "viewer.png")
    b.close()
    viewer.stop()
    server.stop()
    proc = subprocess.Popen([str(BIN / "dp3-collect"), "--out", str(tmp / "teleop.zarr"), "--no-mcap", "--port",
                             "8492"], stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    for line in proc.stdout:
        if "browser view:" in line:
            break
    b = Browser(1400, 900)
    b.open("http://127.0.0.1:8492", wait=10)
    b.key("B")
    for _ in range(15):
        b.key("O")
        time.sleep(0.05)
    time.sleep(2)
    Image.fromarray(b.screenshot()).save(HERE / "screenshots" / "collect.png")
    b.close()
    proc.kill()
    print("wrote", *(HERE / "screenshots").glob("*.png"))


if __name__ == "__main__":
    main()
