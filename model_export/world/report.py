"""The generator's report: ``DIR/report/report.md`` with PNGs.

Sites, sample tracks drawn on their maps, the calibration table against the measured
human-driving figures, the share of samples with more than one plausible future (a junction
or a pad within the horizon), and the manoeuvre mix.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from model_export.data.samples import MANOEUVRES, SPLITS
from model_export.world.roadnet import PAD_KINDS, Site
from service.geometry import site_to_agent


def branching_nodes(site: Site) -> npt.NDArray[np.float64]:
    """(n, 3): x_m, y_m, radius_m of nodes where a vehicle has a choice (junctions, roundabouts, pads)."""
    rows = []
    net = site.network
    for n in net.nodes.values():
        degree = len(net.neighbours(n.node_id))
        if n.kind in ("junction", "roundabout") or (n.kind in PAD_KINDS) or degree >= 3:
            rows.append((n.xy_m[0], n.xy_m[1], max(n.radius_m, 10.0)))
    return np.asarray(rows, dtype=np.float64).reshape(-1, 3)


def multi_future_flags(
    sites: dict[str, Site], site_of_sample: Sequence[str], pose: npt.NDArray[np.float64], speed_mps: npt.NDArray[np.float64],
    horizon_s: float = 6.0,
) -> npt.NDArray[np.bool_]:
    """Whether a decision point (junction, roundabout or pad) lies ahead within the horizon's reach.

    Reach = speed · horizon + the node's radius + 10 m, ahead meaning agent-frame x > −radius
    and |y| < reach (the road may curve).
    """
    out = np.zeros(len(site_of_sample), dtype=bool)
    cache = {k: branching_nodes(v) for k, v in sites.items()}
    for i, sid in enumerate(site_of_sample):
        nodes = cache[sid]
        if nodes.size == 0:
            continue
        rel = site_to_agent(nodes[:, :2], pose[i, :2], float(pose[i, 2]))
        reach = float(speed_mps[i]) * horizon_s + nodes[:, 2] + 10.0
        dist = np.hypot(rel[:, 0], rel[:, 1])
        out[i] = bool(np.any((dist < reach) & (rel[:, 0] > -nodes[:, 2])))
    return out


def _tracks_png(site: Site, tracks: dict[str, np.ndarray], path: Path, max_tracks: int = 12) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from shapely.geometry import MultiPolygon, Polygon

    fig, ax = plt.subplots(figsize=(9, 7), dpi=110)
    ax.set_facecolor("black")
    geom = site.network.drivable
    polys = [geom] if isinstance(geom, Polygon) else list(geom.geoms) if isinstance(geom, MultiPolygon) else []
    for p in polys:
        ax.fill(*p.exterior.xy, color="white", lw=0)
        for r in p.interiors:
            ax.fill(*r.xy, color="black", lw=0)
    sel = np.asarray(tracks["site_id"]).astype(str) == site.site_id
    tid = np.asarray(tracks["track_id"])[sel]
    xs, ys = np.asarray(tracks["x"])[sel], np.asarray(tracks["y"])[sel]
    vt = np.asarray(tracks["vehicle_type"]).astype(str)[sel]
    colours = {"pickup": "tab:blue", "dump_truck": "tab:orange", "haul_truck": "tab:red"}
    for k in list(dict.fromkeys(tid.tolist()))[:max_tracks]:
        m = tid == k
        ax.plot(xs[m], ys[m], lw=1.2, color=colours.get(vt[m][0], "tab:green"))
        ax.plot(xs[m][-1:], ys[m][-1:], "o", ms=3, color=colours.get(vt[m][0], "tab:green"))
    ax.set_aspect("equal")
    ax.set_title(f"{site.site_id}: sample tracks (blue pickup, orange dump truck, red haul truck)")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _mix_png(counts: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.5), dpi=110)
    width = 0.25
    x = np.arange(len(MANOEUVRES))
    for j, split in enumerate(SPLITS):
        total = max(1, counts[split]["samples"])
        ax.bar(x + (j - 1) * width, [counts[split]["per_manoeuvre"][m] / total for m in MANOEUVRES], width, label=split)
    ax.set_xticks(x, MANOEUVRES)
    ax.set_ylabel("share of samples")
    ax.set_title("Manoeuvre mix per split")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# Shape statistics of real open-pit masks (the same measurement as geometry_stats; issue 12's figures)
REAL_GEOMETRY = [
    ("a real mine mask (Jiangtong), road-dominated", 34.0, 49.0, 0.26, 0.04),
    ("another real mine, pad-dominated", 38.0, 108.0, 0.45, 0.21),
]


def geometry_section(sites: list[Site], rep: Path, reference_maps: list[Path], max_sites: int = 24,
                     max_network_sites: int = 8) -> list[str]:
    """Shape statistics per site style against real masks (table, and side-by-side pictures when a real map is
    given), over the first ``max_sites`` sites of each style (a site takes seconds); junctions per km and curvature
    on the first ``max_network_sites`` of them."""
    from model_export.world.geometry_stats import geometry_stats
    from service.maps import load_site_map

    lines = ["", "## Geometry against real mines", "",
             "Road width = twice the distance transform on the skeleton of the drivable mask (0.5 m/px); open ground = "
             "share of the drivable area farther than 15 / 30 m from any edge (`python -m model_export.world.geometry_stats`). "
             "Generated rows are medians over the sites of each style.", "",
             "| | sites | median road width (m) | p90 width (m) | area > 15 m from an edge | area > 30 m from an edge | "
             "junctions per km | curvature p50 / p90 (1/m) |", "|---|---|---|---|---|---|---|---|"]
    by_style: dict[str, list[dict[str, Any]]] = {}
    for site in sites:
        done = by_style.setdefault(site.style, [])
        if site.network.drivable is None or len(done) >= max_sites:
            continue
        done.append(geometry_stats(site.network.drivable, with_network=len(done) < max_network_sites))
    all_widths = []
    for style, stats in sorted(by_style.items()):
        med = [x["road_width_m"]["median"] for x in stats]
        all_widths += med
        p90 = [x["road_width_m"]["p90"] for x in stats]
        o15 = [x["area_over_15m_from_edge"] for x in stats]
        o30 = [x["area_over_30m_from_edge"] for x in stats]
        jk = [x["junctions_per_km"] for x in stats if "junctions_per_km" in x]
        k50 = [x["curvature_per_m"]["p50"] for x in stats if "curvature_per_m" in x]
        k90 = [x["curvature_per_m"]["p90"] for x in stats if "curvature_per_m" in x]
        lines.append(f"| generated, {style}-dominated | {len(stats)} | {np.median(med):.1f} | {np.median(p90):.1f} | "
                     f"{np.median(o15):.1%} | {np.median(o30):.1%} | {np.median(jk):.2f} | {np.median(k50):.4f} / "
                     f"{np.median(k90):.4f} |")
    for ref_path in reference_maps:
        sm = load_site_map(ref_path)
        x = geometry_stats(sm.drivable)
        lines.append(f"| {sm.site_id} (reference map) | 1 | {x['road_width_m']['median']:.1f} | {x['road_width_m']['p90']:.1f} | "
                     f"{x['area_over_15m_from_edge']:.1%} | {x['area_over_30m_from_edge']:.1%} | {x['junctions_per_km']:.2f} | "
                     f"{x['curvature_per_m']['p50']:.4f} / {x['curvature_per_m']['p90']:.4f} |")
        _side_by_side(sites, sm, rep / f"geometry_vs_{sm.site_id}.png")
    for name, w50, w90, a15, a30 in REAL_GEOMETRY:
        lines.append(f"| {name} (issue 12) | 1 | {w50:.0f} | {w90:.0f} | {a15:.0%} | {a30:.0%} | – | – |")
    if all_widths:
        lines += ["", f"Median road width over all generated sites: {np.median(all_widths):.1f} m (target ≥ 26 m)."]
    lines += [f"![{p.name}]({p.name})" for p in sorted(rep.glob("geometry_vs_*.png"))]
    return lines


def _side_by_side(sites: list[Site], ref: Any, path: Path, px_m: float = 4.0) -> None:
    """One road-dominated and one pad-dominated generated site beside the reference map, same scale."""
    import cv2

    from service.maps import render_bitmap

    picks = [next(s for s in sites if s.style == style) for style in ("road", "pad") if any(s.style == style for s in sites)]
    imgs = [render_bitmap(ref.drivable, px_m).mask] + [render_bitmap(s.network.drivable, px_m).mask for s in picks
                                                        if s.network.drivable is not None]
    h = max(i.shape[0] for i in imgs)
    row = np.concatenate([np.pad(i, ((0, h - i.shape[0]), (0, 20)), constant_values=60) for i in imgs], axis=1)
    cv2.imwrite(str(path), row)


def predictability_section(out: Path) -> list[str]:
    """EKF / CV / CTRV figures of the generated drivers against real driving (train split = calibration, test split =
    report)."""
    from model_export.world.predictability import REFERENCE, predictability

    lines = ["", "## Predictability against real driving", "",
             "6-s horizon, 6 states at 2 Hz, the project's own baselines (`python -m model_export.world.predictability`). "
             "Real: the paper's EKF on real mine data; real pickup trajectories at mine junctions (CV, constant turn "
             "rate). Within = ±25 %. The splits are measured as fed, clean and degraded histories mixed "
             "(`model_export/data/feeds.py`); the last column is the test split's clean histories alone (the logged 10 Hz "
             "states, the way both real references were recorded).", "",
             "| figure | real | generated, train | generated, test | within (test) | test, clean histories only |",
             "|---|---|---|---|---|---|"]
    res = {split: predictability(out, split) for split in ("train", "test")}
    for key, ref in REFERENCE.items():
        tr, te = res["train"].get(key), res["test"].get(key)
        ok = res["test"]["checks"].get(key, {}).get("within_25pct")
        clean = res["test"]["clean_only"].get(key)
        lines.append(f"| {key} | {ref} | {tr} | {te} | {'yes' if ok else '**no**'} | {clean} |")
    return lines


def write_report(out: Path, sites: list[Site], tracks: dict[str, np.ndarray], manifest: dict[str, Any], progress: bool = True,
                 reference_maps: list[Path] | None = None) -> Path:
    """Write ``out/report/report.md`` and its figures; returns the Markdown path."""
    rep = out / "report"
    rep.mkdir(exist_ok=True)
    by_id = {s.site_id: s for s in sites}
    lines = ["# Synthetic open-pit dataset — generator report", ""]
    lines += [f"Content hash `{manifest['content_hash']}`, generator v{manifest['generator_version']}, seed {manifest['seed']}, "
              f"{manifest['n_sites']} sites × {manifest['vehicles_per_site']} vehicles × {manifest['duration_s']:.0f} s, "
              f"{manifest['track_rows']} track rows (10 Hz), {manifest['tracks']} tracks.", ""]
    lines += ["## Splits (by site)", "", "| split | sites | samples | short histories | pickup | dump truck | haul truck |", "|---|---|---|---|---|---|---|"]
    for split in SPLITS:
        c = manifest["counts"][split]
        pv = c["per_vehicle"]
        lines.append(f"| {split} | {len(manifest['splits'][split])} | {c['samples']} | {c['short_history']} | "
                     f"{pv['pickup']} | {pv['dump_truck']} | {pv['haul_truck']} |")
    lines += ["", "## Manoeuvre mix", "", "| split | " + " | ".join(MANOEUVRES) + " |", "|---|" + "---|" * len(MANOEUVRES)]
    for split in SPLITS:
        c = manifest["counts"][split]
        tot = max(1, c["samples"])
        lines.append(f"| {split} | " + " | ".join(f"{c['per_manoeuvre'][m] / tot:.1%}" for m in MANOEUVRES) + " |")
    _mix_png(manifest["counts"], rep / "manoeuvre_mix.png")
    lines += ["", "![manoeuvre mix](manoeuvre_mix.png)", ""]
    # multiple plausible futures
    samples_dir = out / manifest["samples"][next(iter(manifest["samples"]))]
    meta = json.loads((samples_dir / "meta.json").read_text())
    lines += ["## Samples with more than one plausible future", "",
              "A sample counts when a junction, roundabout or pad lies ahead within reach of the 6 s horizon "
              "(speed × 6 s + node radius + 10 m): there the same history has several futures.", "",
              "| split | samples | decision point ahead |", "|---|---|---|"]
    for split in SPLITS:
        with np.load(samples_dir / f"{split}.npz") as z:
            pose, state, site_idx = z["pose"], z["state"], z["site"]
        sids = [meta["sites"][split][int(i)] for i in site_idx]
        flags = multi_future_flags(by_id, sids, pose, state[:, 0]) if len(sids) else np.zeros(0, bool)
        share = float(flags.mean()) if flags.size else math.nan
        lines.append(f"| {split} | {len(sids)} | {share:.1%} |")
    # calibration
    lines += ["", "## Calibration against measured human driving", ""]
    from model_export.world.calibration import calibration_table, plot_calibration, render_markdown

    lines.append(render_markdown(calibration_table(tracks)))
    plot_calibration(tracks, rep / "calibration.png")
    lines += ["", "![calibration](calibration.png)"]
    lines += geometry_section(sites, rep, reference_maps or [])
    lines += predictability_section(out)
    # sites and tracks
    lines += ["", "## Sites", "", "Each site's map (drivable white) is `sites/<id>.png`; sample tracks on a few of them:", ""]
    for site in sites[:4]:
        png = rep / f"tracks_{site.site_id}.png"
        _tracks_png(site, tracks, png)
        lines.append(f"![{site.site_id}]({png.name})")
    lines += ["", "| site | drive side | origin (lon, lat) | drivable area (ha) | nodes | roads |", "|---|---|---|---|---|---|"]
    for s in sites:
        area = s.network.drivable.area / 1e4 if s.network.drivable is not None else float("nan")
        lines.append(f"| {s.site_id} | {s.drive_side} | {s.origin_lon_deg:.4f}, {s.origin_lat_deg:.4f} | {area:.1f} | "
                     f"{len(s.network.nodes)} | {len(s.network.edges)} |")
    md = rep / "report.md"
    md.write_text("\n".join(lines) + "\n")
    return md
