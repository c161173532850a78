"""The template check's file edge: scans in, ``report.json`` / ``report.md`` and crop images out.

``report.json`` is :meth:`TemplateCheck.to_json` (per scan: status, reasons and the numbers);
``report.md`` the same as a table; ``crops/<scan>.png`` two views of each scan in the
registered template frame (top: x-y, side: x-z): the points each removal region removed (one
colour per region, its wireframe drawn), the rod points that survive the crops, leaked part
points in red, the bolt-top plane's points. Every file goes through ``cpd_viewer.atomic``.
"""

from __future__ import annotations

import io
import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from cpd_viewer.atomic import write_bytes, write_json, write_text
from cpd_viewer.errors import ScanLoadError, one_line
from cpd_viewer.types import Transform

from .check import ScanCheck, TemplateCheck, check_scan

REPORT_FORMAT = "cpd_viewer.template_check/1"
MAX_DRAWN_POINTS = 60_000
"""Points of a crop image beyond this are subsampled (evenly, deterministic)."""


def truth_poses_from_manifest(path: str | os.PathLike[str]) -> dict[str, Transform]:
    """Scan file name -> true ``T_scan_template`` from a synthetic ``manifest.csv`` (``T00``..``T33``).

    Raises:
        StoreError: The file cannot be read; ValueError: it has no pose columns.
    """
    from cpd_viewer.store import read_csv_rows

    rows = read_csv_rows(Path(path), what="manifest")
    cols = [f"T{i}{j}" for i in range(4) for j in range(4)]
    if rows and not set(cols) <= set(rows[0]):
        raise ValueError(f"{path}: no pose columns T00..T33 (a synthetic manifest has them)")
    out = {}
    for r in rows:
        name = Path(r.get("scan") or r.get("path") or "").name
        try:
            out[name] = np.array([float(r[c]) for c in cols]).reshape(4, 4)
        except (TypeError, ValueError):
            continue
    return out


def check_template(
    template,
    paths: list[Path],
    cfg=None,
    *,
    units: str = "auto",
    truth: dict[str, Transform] | None = None,
    keep_view: bool = True,
) -> TemplateCheck:
    """Load each scan (a file that cannot be read is a failed scan) and check the template on it."""
    from cpd_viewer.config import PipelineConfig, config_hash
    from cpd_viewer.io import load_scan

    cfg = cfg or PipelineConfig()
    out: list[ScanCheck] = []
    for p in paths:
        try:
            scan = load_scan(p, units=units)
        except ScanLoadError as err:
            out.append(ScanCheck(str(p), "fail", (f"load: {one_line(err)}",), {}))
            continue
        T = (truth or {}).get(Path(p).name)
        out.append(check_scan(template, scan, cfg, name=str(p), T_true=T, keep_view=keep_view))
    return TemplateCheck(
        template.name, None if template.path is None else str(template.path), config_hash(cfg), tuple(out)
    )


def _stem(name: str, used: set[str]) -> str:
    s = re.sub(r"[^A-Za-z0-9._-]+", "_", Path(name).stem) or "scan"
    base, k = s, 1
    while s in used:
        k += 1
        s = f"{base}-{k}"
    used.add(s)
    return s


def crop_image(template, check: ScanCheck) -> bytes:
    """The PNG of one scan's crops (top and side view), or b'' when there is nothing to draw."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    v = check.view
    if v is None or not len(v.points):
        return b""
    step = max(1, len(v.points) // MAX_DRAWN_POINTS)
    p, reg = v.points[::step], v.region[::step]
    cmap = plt.get_cmap("tab10")
    fig, axes = plt.subplots(1, 2, figsize=(14, 6), dpi=90, gridspec_kw={"width_ratios": [1.15, 1]})
    for ax, (a, b, label) in zip(axes, ((0, 1, "top view (x-y)"), (0, 2, "side view (x-z)")), strict=True):
        ax.scatter(p[reg < 0, a], p[reg < 0, b], s=0.4, c="0.75", linewidths=0, rasterized=True)
        for i, r in enumerate(template.crop_boxes):
            sel = reg == i
            col = cmap(i % 10)
            if sel.any():
                ax.scatter(p[sel, a], p[sel, b], s=0.4, color=col, alpha=0.35, linewidths=0, rasterized=True)
            try:
                segs = r.edges()
            except ValueError:
                segs = np.zeros((0, 2, 3))
            roi = template.roi.grown(15.0)
            for s0, s1 in segs:
                if roi.contains(np.array([s0]))[0] or roi.contains(np.array([s1]))[0]:
                    ax.plot([s0[a], s1[a]], [s0[b], s1[b]], color=col, lw=0.8)
            ax.plot(
                [],
                [],
                color=col,
                lw=3,
                label=f"{r.name} ({r.kind}): {check.metrics.get('regions', {}).get('removed', {}).get(r.name, 0)}",
            )
        rod = v.rod[:: max(1, len(v.rod) // MAX_DRAWN_POINTS)]
        ax.scatter(rod[:, a], rod[:, b], s=0.8, c="#1a7f37", linewidths=0, rasterized=True, label=f"rod {len(v.rod)}")
        if len(v.bolt_top):
            ax.scatter(
                v.bolt_top[::4, a],
                v.bolt_top[::4, b],
                s=0.6,
                c="#0969da",
                linewidths=0,
                rasterized=True,
                label="bolt-top plane points",
            )
        if len(v.leaked):
            ax.scatter(v.leaked[:, a], v.leaked[:, b], s=6, c="red", linewidths=0, label=f"leaked {len(v.leaked)}")
        lo, hi = template.roi.min, template.roi.max
        ax.set_xlim(lo[a] - 10, hi[a] + 10)
        ax.set_ylim(lo[b] - 10, hi[b] + 10)
        ax.set_aspect("equal")
        ax.set_xlabel(f"template {'xyz'[a]} (mm)")
        ax.set_ylabel(f"template {'xyz'[b]} (mm)")
        ax.set_title(label, fontsize=10)
    axes[0].legend(loc="upper left", fontsize=7, markerscale=4, framealpha=0.8)
    fig.suptitle(
        f"{Path(check.scan).name}: {check.status.upper()}" + (f" -- {check.reasons[0]}" if check.reasons else ""),
        fontsize=10,
    )
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()


def markdown(report: TemplateCheck, images: dict[str, str]) -> str:
    """``report.md``: the summary, a table of the scans, the reasons and the images."""
    c = report.counts()
    lines = [
        f"# Template check: {report.template}",
        "",
        (
            f"Status **{report.status}**: {c['pass']} pass, {c['warn']} warn, {c['fail']} fail of "
            f"{len(report.scans)} scans (pipeline config {report.config_hash})."
        ),
        "",
        (
            "| scan | status | fitness | RMSE (mm) | vs truth (mm / deg) | rod points | leaked | coverage | "
            "plane inliers |"
        ),
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for s in report.scans:
        m = s.metrics
        reg = m.get("registration", {})
        truth = reg.get("error_vs_truth")
        tr = f"{truth['mm']:.3f} / {truth['deg']:.3f}" if truth else ""

        def num(x: Any, fmt: str) -> str:
            return format(x, fmt) if isinstance(x, (int, float)) else ""

        lines.append(
            f"| {Path(s.scan).name} | {s.status} | {num(reg.get('fitness'), '.3f')} | "
            f"{num(reg.get('rmse_mm'), '.3f')} | {tr} | {m.get('rod', {}).get('points_full', '')} | "
            f"{m.get('leakage', {}).get('points_full', '')} | "
            f"{num(m.get('coverage', {}).get('fraction'), '.0%')} | {m.get('plane', {}).get('inliers', '')} |"
        )
    for s in report.scans:
        if s.reasons or s.scan in images:
            lines += ["", f"## {Path(s.scan).name}: {s.status}", ""]
            lines += [f"- {r}" for r in s.reasons]
            if s.scan in images:
                lines += ["", f"![crops]({images[s.scan]})"]
    return "\n".join(lines) + "\n"


IMAGES = ("all", "problems", "none")
"""Which scans get a crop image: every one, those that warn or fail (and the first, as an
example), none."""


def write_report(report: TemplateCheck, out_dir: str | os.PathLike[str], template=None, *, images: str = "all") -> Path:
    """Write ``report.json``, ``report.md`` and ``crops/*.png`` into ``out_dir``; returns ``report.json``.

    Args:
        template: The template the check used (its regions are drawn); loaded from the report's
            path when None.
        images: ``IMAGES``: which scans get a crop image.
    """
    if images not in IMAGES:
        raise ValueError(f"images must be one of {', '.join(IMAGES)}, got {images!r}")
    from cpd_viewer.jsonable import jsonable

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    pngs: dict[str, str] = {}
    drawn = [
        s
        for k, s in enumerate(report.scans)
        if s.view is not None and (images == "all" or (images == "problems" and (k == 0 or s.status != "pass")))
    ]
    if drawn:
        if template is None:
            from cpd_viewer.template import load_template

            template = load_template(report.template_path)
        used: set[str] = set()
        for s in drawn:
            png = crop_image(template, s)
            if png:
                rel = f"crops/{_stem(s.scan, used)}.png"
                write_bytes(out / rel, png)
                pngs[s.scan] = rel
    data = report.to_json()
    for entry in data["scans"]:
        if entry["scan"] in pngs:
            entry["image"] = pngs[entry["scan"]]
    path = write_json(out / "report.json", jsonable(data), indent=1)
    write_text(out / "report.md", markdown(report, pngs))
    return path


__all__ = [
    "IMAGES",
    "MAX_DRAWN_POINTS",
    "REPORT_FORMAT",
    "check_template",
    "crop_image",
    "markdown",
    "truth_poses_from_manifest",
    "write_report",
]
