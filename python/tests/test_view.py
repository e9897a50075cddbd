"""`unshuffle view` in a real headless browser (Debian's chromium-headless-shell, software
WebGL through SwiftShader, the network blocked): each page is read back through its contract
(`<body data-ready data-points data-ellipsoids data-arrows data-objects data-errors
data-draw-ms>`), its counts held against the episode, the dump or the plan it was made from,
and a screenshot checked for the room. Hostile inputs get clear errors, and strings from files
reach the page as text only.

Without a browser these tests are skipped with a message, except under `CI=true`, where they
fail: CI installs one (.ci/run)."""

import json
import math
import os
import re
import shutil
import subprocess
import time
from pathlib import Path

import pytest

import unshuffle
from test_unshuffle import DATA, FAST, WEIGHTS, cli, recording, stage_arrays  # noqa: F401

EPISODES = DATA / "episodes"
# The page of a shipped episode at the default point budget must stay under this many bytes
# and be drawn within this many milliseconds of its navigation start.
MAX_BYTES = 5_000_000
MAX_DRAW_MS = 2000.0
BROWSERS = ["chromium-headless-shell", "chromium", "chromium-browser", "google-chrome"]
# Software WebGL, no sandbox (containers run as root), every host name unresolvable and every
# request sent to a closed proxy: a page that needed the network would fail.
FLAGS = [
    "--no-sandbox",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--host-resolver-rules=MAP * ~NOTFOUND",
    "--proxy-server=http://127.0.0.1:9",
    "--disable-background-networking",
    "--window-size=1280,800",
]


def browser():
    for name in BROWSERS:
        path = shutil.which(name)
        if path:
            return path
    if os.environ.get("CI") == "true":
        pytest.fail("no headless browser under CI=true: .ci/run installs chromium-headless-shell")
    pytest.skip("no headless browser: apt-get install chromium-headless-shell")


def open_page(page, anchor=""):
    """The page's <body> attributes once loaded (the viewer draws before the load event), and
    the DOM as the browser has it."""
    out = subprocess.run(
        [browser(), *FLAGS, "--dump-dom", f"file://{page}{anchor}"],
        capture_output=True, text=True, timeout=120,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    body = re.search(r"<body([^>]*)>", out.stdout)
    assert body, out.stdout[:2000]
    return dict(re.findall(r'data-([a-z-]+)="([^"]*)"', body.group(1))), out.stdout


def screenshot(page, png):
    subprocess.run(
        [browser(), *FLAGS, f"--screenshot={png}", f"file://{page}#top"],
        capture_output=True, timeout=120, check=True,
    )
    from PIL import Image

    return Image.open(png).convert("RGB")


def drawn_share(image, box):
    """The share of pixels in `box` (left, top, right, bottom) that are not the background."""
    import numpy as np

    region = np.asarray(image.crop(box), dtype=np.int16)
    background = np.array([21, 23, 28], dtype=np.int16)
    return float((np.abs(region - background).max(axis=2) > 24).mean())


def assert_drawn(contract, page):
    assert contract["errors"] == "0" and contract["ready"] == "1", contract
    assert float(contract["draw-ms"]) < MAX_DRAW_MS, contract
    size = page.stat().st_size
    assert size < MAX_BYTES, size
    text = page.read_text()
    # Self-contained: no resource from anywhere, and a policy that would refuse one.
    assert "default-src 'none'" in text
    assert not re.search(r"(src|href)\s*=\s*[\"']?(https?:)?//", text)


class Browser:
    """A headless browser driven over the DevTools protocol on a pipe (fds 3 and 4 of the
    child, `--remote-debugging-pipe`): one page, real mouse events, scripts evaluated in it."""

    def __init__(self, url):
        to_child, self._write = os.pipe()
        self._read, from_child = os.pipe()

        def fds():
            a, b = os.dup(to_child), os.dup(from_child)
            os.dup2(a, 3)
            os.dup2(b, 4)

        self.proc = subprocess.Popen(
            [browser(), *FLAGS, "--remote-debugging-pipe", "about:blank"],
            pass_fds=(3, 4), preexec_fn=fds,
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )
        os.close(to_child)
        os.close(from_child)
        self._id, self._buffer, self.session = 0, b"", None
        target = self.call("Target.createTarget", url=url)["targetId"]
        self.session = self.call("Target.attachToTarget", targetId=target, flatten=True)["sessionId"]

    def call(self, method, **params):
        self._id += 1
        message = {"id": self._id, "method": method, "params": params}
        if self.session and not method.startswith("Target."):
            message["sessionId"] = self.session
        os.write(self._write, json.dumps(message).encode() + b"\0")
        while True:
            while b"\0" not in self._buffer:
                chunk = os.read(self._read, 1 << 16)
                assert chunk, "the browser closed its pipe"
                self._buffer += chunk
            line, self._buffer = self._buffer.split(b"\0", 1)
            reply = json.loads(line)
            if reply.get("id") == self._id:
                assert "error" not in reply, reply
                return reply["result"]

    def eval(self, expression):
        r = self.call("Runtime.evaluate", expression=expression, returnByValue=True)
        assert "exceptionDetails" not in r, r
        return r["result"].get("value")

    def click(self, x, y):
        for kind in ["mouseMoved", "mousePressed", "mouseReleased"]:
            self.call("Input.dispatchMouseEvent", type=kind, x=x, y=y, button="left",
                      clickCount=1)

    def close(self):
        self.proc.kill()
        self.proc.wait()
        os.close(self._write)
        os.close(self._read)


# Where a world point is drawn on the page, in CSS pixels (the viewer's own camera matrix).
PROJECT = """(([x, y, z]) => {
  const v = [x - C[0], y - C[1], z - C[2]], m = current.m, r = canvas.getBoundingClientRect();
  const w = m[3] * v[0] + m[7] * v[1] + m[11] * v[2] + m[15];
  return [r.left + ((m[0] * v[0] + m[4] * v[1] + m[8] * v[2] + m[12]) / w * 0.5 + 0.5) * r.width,
          r.top + (0.5 - (m[1] * v[0] + m[5] * v[1] + m[9] * v[2] + m[13]) / w * 0.5) * r.height];
})"""


def episode(name):
    return json.loads((EPISODES / name / "episode.json").read_text())


@pytest.fixture(scope="module")
def dump(tmp_path_factory):
    """`eval --dump` of one shipped episode that the diffusion plan fails, and the failed
    episode's id."""
    tmp = tmp_path_factory.mktemp("dump")
    (tmp / "one").mkdir()
    (tmp / "one" / "test_004_00").symlink_to(EPISODES / "test_004_00")
    cli("eval", "--episodes", tmp / "one", "--weights", WEIGHTS, "--method", "diffusion",
        "--method", "km-geometry", "--dump", tmp / "dump", *FAST)
    return tmp / "dump"


def test_a_dumped_episode_draws_what_the_dump_and_the_episode_hold(dump, tmp_path):
    page = tmp_path / "view.html"
    cli("view", "--dump", dump, "--method", "diffusion_pointer", "--episodes", EPISODES,
        "--out", page)
    contract, dom = open_page(page)
    assert_drawn(contract, page)
    result = json.loads((dump / "diffusion_pointer" / "test_004_00.json").read_text())
    e = episode("test_004_00")
    assert int(contract["objects"]) == len(e["objects"])
    assert int(contract["ellipsoids"]) == sum(map(len, result["components"])) > 0
    changed = len(e["moved"]) + len(e["opened"])
    assert int(contract["arrows"]) == len(result["moves"]) + len(result["openness"]) + changed
    assert 50_000 < int(contract["points"]) <= 200_000
    image = screenshot(page, tmp_path / "view.png")
    # The room fills the middle of the window; the panels sit at its sides.
    w, h = image.size
    assert drawn_share(image, (int(0.3 * w), int(0.2 * h), int(0.7 * w), int(0.8 * h))) > 0.3
    # With no point budget left to draw, the same place is (nearly) background.
    cli("view", "--dump", dump, "--method", "diffusion_pointer", "--episodes", EPISODES,
        "--points", "1", "--out", tmp_path / "empty.html")
    empty = screenshot(tmp_path / "empty.html", tmp_path / "empty.png")
    assert drawn_share(empty, (int(0.3 * w), int(0.2 * h), int(0.7 * w), int(0.8 * h))) < 0.1


def test_a_click_on_an_object_or_a_move_shows_its_numbers(dump, tmp_path):
    page = tmp_path / "view.html"
    cli("view", "--dump", dump, "--method", "diffusion_pointer", "--episodes", EPISODES,
        "--out", page)
    result = json.loads((dump / "diffusion_pointer" / "test_004_00.json").read_text())
    e = episode("test_004_00")
    b = Browser(f"file://{page}#top")
    try:
        for _ in range(100):
            if b.eval("document.body.dataset.ready") == "1":
                break
            time.sleep(0.1)
        info = "document.getElementById('info').textContent"
        # The spoon, fixed by the plan: its box is where the plan put it.
        k = next(k for k, o in enumerate(e["objects"]) if o["name"] == "spoon_0")
        end = result["objects"][k]["end"]["center"]
        # The clouds off, so nothing but the objects layer answers near the box.
        b.eval("layers.forEach((l) => { l.shown = l.key === 'objects'; }); draw(); 0")
        # Where the test projects the box's corners, the GPU drew them: pixels there are not
        # the background (the projection the clicks use is the one the shader draws with).
        corners = b.eval(f"D.plans[0].objects[{k}].corners")
        for corner in corners[:2]:
            x, y = b.eval(f"{PROJECT}({json.dumps(corner)})")
            drawn = b.eval(f"""(() => {{
              const d = window.devicePixelRatio || 1, px = new Uint8Array(4 * 49);
              gl.readPixels(Math.round({x} * d) - 3, canvas.height - Math.round({y} * d) - 3, 7, 7,
                            gl.RGBA, gl.UNSIGNED_BYTE, px);
              let n = 0;
              for (let i = 0; i < 49; i++) n += Math.abs(px[4 * i] - 21) + Math.abs(px[4 * i + 1] - 23) > 30;
              return n;
            }})()""")
            assert drawn > 0, (corner, x, y)
        b.click(*b.eval(f"{PROJECT}({json.dumps(end)})"))
        text = b.eval(info)
        assert "spoon_0" in text and "category  spoon" in text and "status    fixed" in text, text
        assert re.search(r"IoU with goal 0\.7\d\d", text), text
        # The plan's first move, clicked at its midpoint.
        b.eval("layers.forEach((l) => { l.shown = l.key === 'moves0'; }); draw(); 0")
        m = result["moves"][0]
        mid = [(a + c) / 2 for a, c in zip(m["from"], m["to"])]
        b.click(*b.eval(f"{PROJECT}({json.dumps(mid)})"))
        text = b.eval(info)
        assert f"confidence {m['confidence']:.3f}" in text and "agreement" in text, text
        assert e["objects"][m["object"]]["name"] in text, text
        # A click on empty floor hides the numbers.
        b.click(5, 795)
        assert b.eval("getComputedStyle(document.getElementById('info')).display") == "none"
        # A drag orbits (yaw by 0.008 a pixel), a shift-drag pans, the wheel zooms.
        camera = "[cam.yaw, cam.pitch, cam.distance, ...cam.target]"
        before = b.eval(camera)
        b.call("Input.dispatchMouseEvent", type="mousePressed", x=700, y=400, button="left",
               clickCount=1)
        b.call("Input.dispatchMouseEvent", type="mouseMoved", x=800, y=400, button="left")
        b.call("Input.dispatchMouseEvent", type="mouseReleased", x=800, y=400, button="left",
               clickCount=1)
        after = b.eval(camera)
        assert abs(after[0] - (before[0] - 0.8)) < 1e-6 and after[2:] == before[2:], after
        b.call("Input.dispatchMouseEvent", type="mousePressed", x=700, y=400, button="left",
               clickCount=1, modifiers=8)
        b.call("Input.dispatchMouseEvent", type="mouseMoved", x=650, y=420, button="left",
               modifiers=8)
        b.call("Input.dispatchMouseEvent", type="mouseReleased", x=650, y=420, button="left",
               clickCount=1, modifiers=8)
        panned = b.eval(camera)
        assert panned[:3] == after[:3] and panned[3:] != after[3:], panned
        b.call("Input.dispatchMouseEvent", type="mouseWheel", x=700, y=400, deltaX=0, deltaY=200)
        for _ in range(50):
            zoomed = b.eval(camera)
            if zoomed[2] != panned[2]:
                break
            time.sleep(0.05)
        assert abs(zoomed[2] / panned[2] - math.exp(0.2)) < 1e-6, zoomed
        # The top view button looks straight down.
        b.eval("[...document.querySelectorAll('button')].find((x) => x.textContent === 'top view').click(); 0")
        assert b.eval("cam.pitch") > 1.57
    finally:
        b.close()


def test_an_episode_planned_here_has_one_layer_a_plan(tmp_path):
    page = tmp_path / "view.html"
    cli("view", EPISODES / "test_000_00", "--weights", WEIGHTS, "--baseline", "--out", page,
        *FAST)
    contract, dom = open_page(page)
    assert_drawn(contract, page)
    e = episode("test_000_00")
    assert int(contract["objects"]) == len(e["objects"])
    # Both plans' metrics are in the corner.
    assert dom.count("<td>Fixed Strict</td>") == 2
    assert int(contract["arrows"]) >= len(e["moved"]) + len(e["opened"])


def test_a_recording_and_its_plan_from_the_command_line_and_from_python(recording, tmp_path):
    rec = [
        "--walkthrough", recording / "walkthrough", "--unshuffle", recording / "unshuffle",
        "--intrinsics", recording / "intrinsics.json", "--openables",
        recording / "openables.json",
    ]
    plan = tmp_path / "plan.json"
    cli("plan", *rec, "--weights", WEIGHTS, "--out", plan, *FAST)
    p = json.loads(plan.read_text())
    page = tmp_path / "cli.html"
    cli("view", *rec, "--plan", plan, "--weights", WEIGHTS, "--out", page)
    contract, _ = open_page(page)
    assert_drawn(contract, page)
    assert int(contract["arrows"]) == len(p["moves"]) + len(p["openness"])
    assert contract["objects"] == "0"
    # The package writes the same page from its own plan output.
    same = tmp_path / "python.html"
    size = unshuffle.view(
        stage_arrays(recording / "walkthrough"), recording / "unshuffle",
        recording / "intrinsics.json", p, same, openables=recording / "openables.json",
        weights=WEIGHTS, backend="cpu",
    )
    assert size == same.stat().st_size
    again, _ = open_page(same)
    keys = ["ready", "errors", "points", "ellipsoids", "arrows", "objects"]
    assert {k: again[k] for k in keys} == {k: contract[k] for k in keys}


def run_failing(*args):
    binary = os.environ.get("UNSHUFFLE_BIN", str(DATA.parent / "target" / "release" / "unshuffle"))
    out = subprocess.run([binary, "--backend", "cpu", *map(str, args)], capture_output=True,
                         text=True)
    assert out.returncode != 0, out.stdout
    assert "panicked" not in out.stderr, out.stderr
    return out.stderr


def test_hostile_plans_and_episodes_get_clear_errors(recording, dump, tmp_path):
    rec = [
        "--walkthrough", recording / "walkthrough", "--unshuffle", recording / "unshuffle",
        "--intrinsics", recording / "intrinsics.json",
    ]
    good = {"version": 1, "openness": [], "moves": [{
        "from": [0.0, 0.5, 0.0], "to": [1.0, 0.5, 0.0], "yaw": None, "confidence": 0.9,
        "agreement": 1.0, "to_covariance": [[0.01, 0, 0], [0, 0.01, 0], [0, 0, 0.01]]}]}
    cases = {
        "huge": ({**good, "moves": [{**good["moves"][0], "to": [1e300, 0.5, 0.0]}]}, "1000 m"),
        "confidence": ({**good, "moves": [{**good["moves"][0], "confidence": 7}]}, "not in [0, 1]"),
        "missing": ({"version": 1, "moves": []}, "missing field `openness`"),
    }
    for name, (plan, message) in cases.items():
        path = tmp_path / f"{name}.json"
        path.write_text(json.dumps(plan))
        err = run_failing("view", *rec, "--plan", path, "--out", tmp_path / f"{name}.html")
        assert str(path) in err and message in err, err
        assert not (tmp_path / f"{name}.html").exists()
    nan = tmp_path / "nan.json"
    nan.write_text(json.dumps(good).replace("0.9", "NaN"))
    assert "invalid plan" in run_failing("view", *rec, "--plan", nan, "--out", tmp_path / "n.html")
    with pytest.raises(unshuffle.UnshuffleError, match="not in"):
        unshuffle.view(recording / "walkthrough", recording / "unshuffle",
                       recording / "intrinsics.json",
                       {**good, "moves": [{**good["moves"][0], "agreement": -1}]},
                       tmp_path / "py.html", openables=[])
    # Episodes: a NaN, an absurd number, a missing field.
    source = json.loads((EPISODES / "test_000_00" / "episode.json").read_text())
    for name, edit in {
        "nan": lambda e: e["objects"][0]["goal"].update(center="NaN"),
        "huge": lambda e: e["objects"][0]["start"].update(center=[1e308, 0.0, 0.0]),
        "missing": lambda e: e["objects"][0].pop("goal"),
    }.items():
        e = json.loads(json.dumps(source))
        edit(e)
        d = tmp_path / f"episode_{name}"
        d.mkdir()
        (d / "episode.json").write_text(json.dumps(e))
        err = run_failing("view", d, "--baseline", "--out", tmp_path / f"e_{name}.html")
        assert str(d / "episode.json") in err, err
    # A dump's row whose move lies 10^300 m away.
    bad = tmp_path / "bad_dump"
    shutil.copytree(dump, bad)
    row = bad / "diffusion_pointer" / "test_004_00.json"
    r = json.loads(row.read_text())
    r["moves"][0]["to"][0] = 1e300
    row.write_text(json.dumps(r))
    err = run_failing("view", "--dump", bad, "--method", "diffusion_pointer", "--episodes",
                      EPISODES, "--out", tmp_path / "d.html")
    assert str(row) in err and "1000 m" in err, err
    err = run_failing("view", "--dump", bad, "--method", "nothing", "--episodes", EPISODES,
                      "--out", tmp_path / "d.html")
    assert "diffusion_pointer" in err, err
    # A row of a dump made before dumps held components, and a row renamed to another id.
    old = {k: v for k, v in r.items() if k not in ("components", "predictions")}
    row.write_text(json.dumps(old))
    err = run_failing("view", "--dump", bad, "--method", "diffusion_pointer", "--episodes",
                      EPISODES, "--out", tmp_path / "d.html")
    assert str(row) in err and "made before" in err, err
    r["id"] = "../test_000_00"
    r["moves"][0]["to"][0] = 1.0
    row.write_text(json.dumps(r))
    err = run_failing("view", "--dump", bad, "--method", "diffusion_pointer", "--episodes",
                      EPISODES, "--out", tmp_path / "d.html")
    assert "not of the episode its name says" in err, err


def test_names_from_an_episode_reach_the_page_as_text(tmp_path):
    evil = '</script><img src=x onerror="document.title=1"><b id=injected>'
    e = json.loads((EPISODES / "test_000_00" / "episode.json").read_text())
    e["objects"][0]["name"] = evil
    # An id names a file, so it has no `/`; it can still hold a tag.
    e["id"] = '<img src=x onerror="document.title=1">'
    d = tmp_path / "evil"
    d.mkdir()
    (d / "episode.json").write_text(json.dumps(e))
    page = tmp_path / "evil.html"
    cli("view", d, "--baseline", "--out", page)
    text = page.read_text()
    assert "<img" not in text and "<b id" not in text
    contract, dom = open_page(page)
    assert contract["errors"] == "0" and contract["ready"] == "1", contract
    assert "<img" not in dom and 'id="injected"' not in dom
    # The id is the page's title and heading, as text.
    assert "episode &lt;img src=x" in dom
