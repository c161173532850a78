"""Browser benchmark of the labelling loop: what a keyboard-only annotator feels.

Headless Debian chromium (software WebGL) on the demo workspace (5 fasteners x 14 states at
scale 0.5, the default display budget). Per label keypress on the canvas (filter 'Unlabelled',
auto-advance on), timed in the page from its keydown event: until the next scan's header is in
the page, until its cloud is in the page's scene and two frames have been rendered after it
("drawn"), and the websocket bytes the page received for it. The annotator looks at each scan
for one second before the key (the prefetch of the next scan runs meanwhile). Then bursts of ten
quick ArrowRight presses on the focused k slider:
the time until the last value's run is drawn, and how many pipeline runs the burst cost.

    .venv/bin/python bench/bench_browser.py [--workspace demo_workspace] [--labels 20]

Writes bench/results/browser.json (command, commit, machine, medians). Never collected by pytest.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import RESULTS, git_commit, machine, write_result  # noqa: E402

ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
CANVAS = "canvas[data-engine^='three.js']"
JS_ARM = """([n, header]) => {
  const m = window.__viserMutable;
  const arrayOf = () => { const o = m && m.nodeRefFromName && m.nodeRefFromName[n]; let arr = null;
    if (o) o.traverse((c) => {
      if (!arr && c.geometry && c.geometry.attributes && c.geometry.attributes.position)
        arr = c.geometry.attributes.position.array;
    });
    return arr; };
  const old = arrayOf();
  const r = window.__cpdRun = {t0: null, header: null, drawn: null, done: false};
  const onKey = () => { if (r.t0 === null) r.t0 = performance.now(); };
  document.addEventListener("keydown", onKey, true);
  const tick = () => {
    if (r.t0 !== null) {
      if (r.header === null && Array.from(document.querySelectorAll("strong")).some((e) => e.textContent === header))
        r.header = performance.now() - r.t0;
      const a = arrayOf();
      if (r.drawn === null && a && a !== old) {
        requestAnimationFrame(() => requestAnimationFrame(() => { r.drawn = performance.now() - r.t0; }));
        r.drawn = -1;
      }
      if (r.header !== null && r.drawn !== null && r.drawn >= 0) {
        r.done = true; document.removeEventListener("keydown", onKey, true); return;
      }
    }
    setTimeout(tick, 5);
  };
  tick();
  return !!old;
}"""


def med(xs: list[float]) -> float:
    return round(float(statistics.median(xs)), 1) if xs else float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workspace", help="a demo workspace to copy (default: build one, as `make demo` does)")
    ap.add_argument("--labels", type=int, default=20, help="label keypresses measured")
    ap.add_argument("--bursts", type=int, default=5, help="k-slider bursts measured")
    ap.add_argument("--budget", type=int, default=None, help="display budget (default: the app's default)")
    ap.add_argument(
        "--software-budget",
        default="app",
        help="budget for a software-WebGL browser: a number, 'none' (keep --budget) or 'app' (the app's default)",
    )
    ap.add_argument("--out", default=str(RESULTS / "browser.json"))
    args = ap.parse_args()
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        print("error: chromium not installed (apt-get install chromium)", file=sys.stderr)
        return 1
    import viser
    from playwright.sync_api import sync_playwright

    from cpd_viewer.commands.demo import build_demo
    from cpd_viewer.gui.app import ViewerApp
    from cpd_viewer.workspace import Workspace

    tmp = Path(tempfile.mkdtemp(prefix="bench_browser_"))
    root = tmp / "ws"
    if args.workspace:
        shutil.copytree(args.workspace, root)
    else:
        build_demo(root, log=lambda m: None, progress=False)
    ws = Workspace.open(root)
    with contextlib.redirect_stdout(io.StringIO()):
        server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    kw: dict = {"budget": args.budget} if args.budget else {}
    if args.software_budget != "app":
        kw["software_budget"] = None if args.software_budget == "none" else int(args.software_budget)
    app = ViewerApp(server, ws, per_client=True, annotator="bench", **kw)
    received: list[int] = []
    out: dict = {}

    def say(msg: str) -> None:
        print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)

    with sync_playwright() as p:
        say("browser")
        browser = p.chromium.launch(executable_path=chromium, args=ARGS)
        page = browser.new_context(viewport={"width": 1400, "height": 900}).new_page()
        page.on(
            "websocket",
            lambda w: w.on("framereceived", lambda f: received.append(len(f) if isinstance(f, (bytes, str)) else 0)),
        )
        page.goto(f"http://127.0.0.1:{server.get_port()}/")
        page.wait_for_selector(CANVAS, timeout=60_000)
        t0 = time.monotonic()
        while not app.sessions and time.monotonic() - t0 < 60:
            time.sleep(0.05)
        s = next(iter(app.sessions.values()))
        time.sleep(1.0)  # the renderer probe's answer (a software renderer lowers the budget)
        assert s.wait_idle(120)
        say(f"session on scan #{s.scan_id}")
        page.wait_for_function(
            "(n) => !!(window.__viserMutable.nodeRefFromName[n])", arg="/scan/raw/points", timeout=60_000
        )
        say("scene on the page")
        page.get_by_role("combobox", name="Filter").click()
        page.get_by_role("option", name="Unlabelled", exact=True).click()
        time.sleep(1.0)
        say("filter set")
        bb = page.locator(CANVAS).bounding_box()

        def focus() -> None:
            page.mouse.click(bb["x"] + bb["width"] * 0.5, bb["y"] + bb["height"] * 0.85)

        header_ms, drawn_ms, mbytes, hits0 = [], [], [], s.prefetch_hits
        for i in range(args.labels + 1):
            assert s.wait_idle(120)
            time.sleep(1.0)  # the annotator looks at the scan (and the prefetch runs)
            before, n0 = s.scan_id, len(received)
            nxt = s.labelling.next_after_label(before)
            focus()
            page.evaluate(JS_ARM, ["/scan/raw/points", f"#{nxt}"])  # the header's bold scan id
            page.keyboard.press(str(i % 7))
            page.wait_for_function("() => window.__cpdRun.done", timeout=60_000, polling=50)
            run = page.evaluate("() => window.__cpdRun")
            t_header, t_drawn = float(run["header"]), float(run["drawn"])
            assert s.scan_id == nxt, (s.scan_id, nxt)
            assert s.wait_idle(120)
            time.sleep(0.3)
            if i == 0:
                continue  # warm-up
            say(f"label {i}: drawn {t_drawn:.0f} ms, header {t_header:.0f} ms, {sum(received[n0:]) / 1e6:.2f} MB")
            header_ms.append(t_header)
            drawn_ms.append(t_drawn)
            mbytes.append(sum(received[n0:]) / 1e6)
        out["label_to_next_scan"] = {
            "header_ms_median": med(header_ms),
            "drawn_ms_median": med(drawn_ms),
            "drawn_ms_max": round(max(drawn_ms), 1),
            "mb_per_scan_median": round(float(statistics.median(mbytes)), 3),
            "labels": len(drawn_ms),
            "prefetch_hits": s.prefetch_hits - hits0,
            "display_budget": s.ctx.budget,
            "renderer_note": s.layers.renderer_md.content,
            "points_shown_raw": s.ctx.counts.get("raw", (0, 0))[0],
        }
        # Slider bursts: ten quick presses on the focused k slider.
        page.get_by_role("tab", name="Pipeline").click()
        slider = page.locator(
            "xpath=//label[normalize-space()='k (normals)']/ancestor::div[contains(@class,'mantine-Flex-root')][1]"
        ).locator("[role=slider]")
        settle_ms, runs = [], []
        for b in range(args.bursts):
            assert s.wait_idle(120)
            time.sleep(0.5)
            slider.focus()
            k0, u0 = s.pipeline.k_slider.value, s.updates
            key = "ArrowRight" if b % 2 == 0 else "ArrowLeft"
            t = time.perf_counter()
            for _ in range(10):
                page.keyboard.press(key)
            want = k0 + (10 if key == "ArrowRight" else -10)
            while not (s.result is not None and s.result.config.normals.k == want and s.worker.idle):
                time.sleep(0.005)
            settle_ms.append((time.perf_counter() - t) * 1e3)
            runs.append(s.updates - u0)
        out["k_slider_burst_of_10"] = {
            "settle_ms_median": med(settle_ms),
            "pipeline_runs_median": statistics.median(runs),
            "bursts": len(settle_ms),
        }
        browser.close()
    cyc = out["label_to_next_scan"]["drawn_ms_median"] / 1e3
    out["labels_per_hour"] = {"machine_bound": round(3600 / cyc), "with_2s_per_decision": round(3600 / (cyc + 2.0))}
    data = {
        "bench": "browser",
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "commit": git_commit(),
        "machine": machine(),
        "browser": "headless Debian chromium, software WebGL (SwiftShader)",
        "workspace": {"scans": ws.store.counts().total, "source": args.workspace or "build_demo defaults"},
        "targets": {"drawn_ms_median": 500, "mb_per_scan": 1.5},
        "results": out,
    }
    path = write_result(Path(args.out).stem, data) if Path(args.out).parent == RESULTS else None
    if path is None:
        from cpd_viewer.atomic import write_json

        path = write_json(Path(args.out), data, indent=1)
    print(out)
    print(f"wrote {path}")
    app.close()
    with contextlib.redirect_stdout(io.StringIO()):
        server.stop()
    ws.close()
    shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
