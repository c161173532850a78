"""Viewer update latency: a k or p slider change -> overlays updated, on a full-resolution scan.

Server side, as the app does it: the slider callback posts the new config to the session's
latest-request-wins worker, which re-runs only the affected stages (``run_pipeline(previous=)``)
and redraws the changed layers (normals, centerline, projection lines, the distance profile).
Measured from the assignment ``slider.value = x`` (what a browser's update triggers) to the last
scene update queued. Also measured, as a cross-check, until a websocket client (a fake browser,
tests/gui/fake_client.py) has received the new projection lines. Target: <= 100 ms.

    .venv/bin/python bench/bench_viewer.py [--repeats 15] [--scale 1.0]

Writes bench/results/viewer.json.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "bench" / "results"
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT / "bench"))

from _common import git_commit, machine  # noqa: E402


def _stats(ms: list[float]) -> dict:
    a = np.asarray(ms)
    return {
        "median_ms": round(float(np.median(a)), 2),
        "min_ms": round(float(a.min()), 2),
        "p90_ms": round(float(np.percentile(a, 90)), 2),
        "max_ms": round(float(a.max()), 2),
        "n": len(ms),
    }


def make_scan_file(out: Path, scale: float, seed: int) -> tuple[Path, dict]:
    """One full-resolution synthetic WJ-8 scan (binary PLY) at 135 degrees."""
    from cpd_viewer.io import write_ply
    from cpd_viewer.synth import ScannerConfig, make_fastener, scan_fastener
    from cpd_viewer.synth.scanner import fastener_rng

    fastener = make_fastener(fastener_rng(seed, 0), fastener_id=0)
    s = scan_fastener(fastener, 135, "tighten", np.random.default_rng(seed), ScannerConfig(scale=scale))
    write_ply(out, s.scan.points.astype(np.float32))
    return out, {
        "n_points": int(s.scan.n_points),
        "grid": list(s.scan.organized_shape or ()),
        "scale": scale,
        "angle_deg": 135,
        "seed": seed,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument(
        "--scale", type=float, default=1.0, help="synthetic camera scale (1 = 1280 x 1024, full resolution)"
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-client", action="store_true", help="skip the websocket cross-check")
    ap.add_argument("--out", default=str(RESULTS / "viewer.json"))
    args = ap.parse_args()

    import viser

    from cpd_viewer.gui.app import ViewerApp
    from cpd_viewer.template import load_template
    from cpd_viewer.workspace import Workspace

    try:
        load_template()
    except Exception as err:  # noqa: BLE001
        print(f"error: the shipped WJ-8 template is needed: {err}", file=sys.stderr)
        return 1
    tmp = Path(tempfile.mkdtemp(prefix="bench_viewer_"))
    scan_path, scan_info = make_scan_file(tmp / "scan.ply", args.scale, args.seed)
    ws = Workspace.init(tmp / "ws")
    ws.import_paths([scan_path])
    with contextlib.redirect_stdout(io.StringIO()):
        server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    app = ViewerApp(server, ws, per_client=False)
    s = app.shared
    assert s is not None and s.wait_idle(120)
    if s.result is None or not s.result.ok:
        print(f"error: pipeline failed on the bench scan: {s.result and s.result.error}", file=sys.stderr)
        return 1
    first_load = dict(s.last_timing)
    client = None
    if not args.no_client:
        from gui.fake_client import FakeClient

        client = FakeClient(server.get_port())
        # The bench drives the server-wide session; the client just watches its scene.
        client.wait_for(lambda: "/scan/projections/lines" in client.scene, 60, "initial scene")

    def client_seen(before: int) -> bool:
        return client is not None and client.scene_updates.get("/scan/projections/lines", 0) > before

    results: dict[str, dict] = {}
    for name, handle, values in (
        ("k", s.pipeline.k_slider, [20, 16, 24, 12, 18]),
        ("p", s.pipeline.p_slider, [3000, 4000, 5000, 2000, 4500]),
    ):
        server_ms, pipeline_ms, draw_ms, client_ms = [], [], [], []
        stage_ms: dict[str, list[float]] = {}
        for i in range(args.repeats + 2):  # the first two are warm-up
            v = values[i % len(values)]
            if handle.value == v:
                v = values[(i + 1) % len(values)]
            before = client.scene_updates.get("/scan/projections/lines", 0) if client else 0
            t0 = time.perf_counter()
            handle.value = v  # fires the callback: config -> worker
            assert s.wait_idle(60)
            t1 = time.perf_counter()
            if client is not None:
                client.wait_for(lambda before=before: client_seen(before), 30, "client update", poll=0.001)
                t2 = time.perf_counter()
            if i < 2:
                continue
            server_ms.append((t1 - t0) * 1e3)
            pipeline_ms.append(s.last_timing["pipeline_ms"])
            for st, v in s.result.timings_ms.items():
                if st != "total" and st not in s.result.reused:
                    stage_ms.setdefault(st, []).append(v)
            draw_ms.append(s.last_timing["draw_ms"])
            if client is not None:
                client_ms.append((t2 - t0) * 1e3)
        results[name] = {
            "server_update": _stats(server_ms),
            "pipeline_rerun": _stats(pipeline_ms),
            "scene_update": _stats(draw_ms),
            **({"to_websocket_client": _stats(client_ms)} if client_ms else {}),
            "rerun_stages_median_ms": {st: round(float(np.median(v)), 2) for st, v in stage_ms.items()},
            "reused_stages": list(s.result.reused),
        }
        print(
            f"{name}: server {results[name]['server_update']['median_ms']:.1f} ms median "
            f"(pipeline {results[name]['pipeline_rerun']['median_ms']:.1f}, "
            f"draw {results[name]['scene_update']['median_ms']:.1f})"
            + (
                f", at a websocket client {results[name]['to_websocket_client']['median_ms']:.1f} ms"
                if client_ms
                else ""
            )
        )
    r = s.result
    data = {
        "bench": "viewer",
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "commit": git_commit(),
        "machine": machine(),
        "versions": {"numpy": np.__version__, "viser": viser.__version__},
        "input": {
            **scan_info,
            "rod_points": int(len(r.crop.rod_points)),
            "centerline_points": int(len(r.centerline.points)),
            "display_budget": s.ctx.budget,
            "normals_drawn": s.ctx.counts.get("normals", (0, 0))[0],
        },
        "target_ms": 100,
        "first_load": {k: round(v, 1) for k, v in first_load.items()},
        "results": results,
        "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1),
    }
    from cpd_viewer.atomic import write_json

    out = write_json(Path(args.out), data, indent=1)
    print(f"wrote {out}")
    if client is not None:
        client.close()
    app.close()
    with contextlib.redirect_stdout(io.StringIO()):
        server.stop()
    ws.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
