"""`unshuffle view` on every shipped episode: the page's size and how long a headless browser
takes to draw it (the page's own `data-draw-ms`, navigation start to the first finished frame,
and the browser process's wall time), at the default point budget.

    python benches/view_pages.py [--unshuffle target/release/unshuffle] [--browser chromium-headless-shell]
"""

import argparse
import re
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FLAGS = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
         "--host-resolver-rules=MAP * ~NOTFOUND", "--proxy-server=http://127.0.0.1:9",
         "--window-size=1280,800"]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--unshuffle", default=str(ROOT / "target" / "release" / "unshuffle"))
    ap.add_argument("--browser", default=shutil.which("chromium-headless-shell") or "chromium")
    a = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for ep in sorted(p for p in (ROOT / "data" / "episodes").iterdir() if p.is_dir()):
            page = Path(tmp) / f"{ep.name}.html"
            subprocess.run([a.unshuffle, "--backend", "cpu", "view", ep, "--weights",
                            ROOT / "data" / "pointer.safetensors", "--baseline",
                            "--sample-steps", "20", "--chains", "8", "--out", page],
                           check=True, capture_output=True)
            t0 = time.perf_counter()
            out = subprocess.run([a.browser, *FLAGS, "--dump-dom", f"file://{page}"],
                                 check=True, capture_output=True, text=True)
            wall = time.perf_counter() - t0
            body = dict(re.findall(r'data-([a-z-]+)="([^"]*)"', re.search(r"<body([^>]*)>", out.stdout).group(1)))
            assert body["ready"] == "1" and body["errors"] == "0", body
            rows.append((ep.name, page.stat().st_size / 1e6, int(body["points"]), float(body["draw-ms"]), wall))
            print(f"{ep.name}  {rows[-1][1]:.2f} MB  {rows[-1][2]} points  drawn {rows[-1][3]:.0f} ms  browser {wall:.2f} s", flush=True)
    sizes, draws, walls = zip(*[(r[1], r[3], r[4]) for r in rows])
    print(f"{len(rows)} pages: {min(sizes):.2f}-{max(sizes):.2f} MB, drawn in {min(draws):.0f}-{max(draws):.0f} ms "
          f"(median {sorted(draws)[len(draws) // 2]:.0f}), browser process {min(walls):.2f}-{max(walls):.2f} s")


if __name__ == "__main__":
    main()
