"""The evaluation's Markdown report and plots (:func:`write_report`), from :func:`model_export.evaluation.evaluate.evaluate`'s result."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from model_export.evaluation.evaluate import STATIONARY_SPEED_MPS

SET_TITLES = {"test": "generated test sites", "real": "real-geometry set"}


def _titles(res: dict[str, Any]) -> dict[str, str]:
    """Each set's title: ``SET_TITLES``, or what the evaluation says it scored instead (``--split val``)."""
    return {**SET_TITLES, **res.get("set_titles", {})}


def _f(v: Any, fmt: str = ".3f") -> str:
    return "–" if v is None else format(v, fmt)


def _plot_table(res: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [k for k in ("test", "real") if k in res]
    fig, axes = plt.subplots(len(keys), 3, figsize=(12, 3.4 * len(keys)), dpi=110, squeeze=False)
    for row, key in enumerate(keys):
        rows = res[key]["rows"]
        names = [r["method"] for r in rows]
        colours = ["grey", "silver", "darkgrey"] + ["tab:red"] * (len(rows) - 3)
        for ax, metric, label in zip(axes[row], ("minADE", "minFDE", "miss_rate"),
                                     ("minADE (m)", "minFDE (m)", "miss rate (FDE > 2 m)")):
            ax.bar(names, [r[metric] for r in rows], color=colours)
            ax.set_title(f"{label}, {_titles(res)[key]}", fontsize=9)
            ax.tick_params(axis="x", rotation=40, labelsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _plot_reliability(res: dict[str, Any], path: Path) -> bool:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    series = [(key, m, c) for key in ("test", "real") if key in res for m, c in res[key]["calibration"].items()]
    if not series:
        return False
    fig, ax = plt.subplots(figsize=(5, 5), dpi=110)
    ax.plot([0, 1], [0, 1], color="grey", lw=1, ls="--", label="perfectly calibrated")
    for key, m, c in series:
        xs = [b["mean_probability"] for b in c["bins"]]
        ys = [b["hit_rate"] for b in c["bins"]]
        ax.plot(xs, ys, marker="o", label=f"{m}, {_titles(res)[key]} (ECE {c['ece']:.3f})")
    ax.set_xlabel("top mode's probability (bin mean)")
    ax.set_ylabel("share of samples where the top mode is the best one")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return True


def _main_table(part: dict[str, Any]) -> list[str]:
    lines = ["| method | minADE (m) | minFDE (m) | miss rate | / EKF minADE | Waymo miss 3 s / 6 s | soft mAP 3 s / 6 s | "
             "brier-minFDE | top-1 ADE (m) | ECE | junction coverage | off-road modes raw → filtered |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in part["rows"]:
        lines.append(
            f"| {r['method']} | {r['minADE']:.3f} | {r['minFDE']:.3f} | {r['miss_rate']:.3f} | {r['over_ekf_minADE']:.3f} | "
            f"{_f(r.get('waymo_miss_rate_3s'))} / {_f(r.get('waymo_miss_rate_6s'))} | "
            f"{_f(r.get('soft_mAP_3s'))} / {_f(r.get('soft_mAP_6s'))} | {r['brier_minFDE']:.3f} | {r['top1_ADE']:.3f} | "
            f"{_f(r.get('ece'))} | {_f(r.get('junction_coverage'))} | "
            f"{r['offroad_modes_raw']:.2%} → {r['offroad_modes_filtered']:.2%} |")
    return lines


def _breakdown(part: dict[str, Any], which: str, groups: list[str]) -> list[str]:
    lines = ["| method | " + " | ".join(groups) + " |", "|---|" + "---|" * len(groups)]
    for m, b in part["breakdowns"].items():
        d = b[which]
        cells = [f"{d[g]['minADE']:.2f} / {d[g]['minFDE']:.2f} / {d[g]['miss_rate']:.2f} ({d[g]['samples']})" if g in d
                 else "–" for g in groups]
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    return lines


BREAKDOWNS = (("Per horizon", "horizon", ["2s", "4s", "6s"]),
              ("Per vehicle type", "vehicle", ["pickup", "dump_truck", "haul_truck"]),
              ("Per place", "place", ["junction", "pad", "bend", "road"]),
              ("Per input quality, as fed", "input", ["clean", "degraded"]),
              ("Per manoeuvre", "manoeuvre", ["straight", "turns", "stops"]),
              ("Per drive side", "drive_side", ["right", "left"]))


def set_tables(part: dict[str, Any], level: str = "###") -> list[str]:
    """Markdown lines of one evaluated set (:func:`model_export.evaluation.evaluate.evaluate_set`'s result): the main
    table, then one table per breakdown under ``level`` headings."""
    lines = _main_table(part)
    for title, which, groups in BREAKDOWNS:
        lines += ["", f"{level} {title} (minADE / minFDE / miss rate, samples)", ""] + _breakdown(part, which, groups)
    return lines


def _feeds_table(fc: dict[str, Any]) -> list[str]:
    cls = fc["classes"]
    lines = [f"{fc['samples']} windows, the same in every class.", "",
             "| method | " + " | ".join(cls) + " |", "|---|" + "---|" * len(cls)]
    for m, d in fc["methods"].items():
        lines.append(f"| {m} | " + " | ".join(f"{d[c]['minADE']:.3f} ({d[c]['over_clean']:.2f}×)" for c in cls) + " |")
    anchor = fc.get("anchor")
    if anchor:
        lines.append("| newest position off the truth, m: as reported / the raster's anchor / EKF-filtered | "
                     + " | ".join(f"{anchor[c]['reported_m']:.3f} / {anchor[c].get('anchor_m', float('nan')):.3f} / "
                                  f"{anchor[c]['filtered_m']:.3f}" for c in cls) + " |")
        lines += ["", "Every mode starts from the agent frame's origin (the raster spec's anchor: the newest position as "
                  "reported, or dead-reckoned from the history) and the future is scored where the vehicle "
                  "really goes, so a predictor that knew each future movement exactly, relative to the vehicle, would "
                  "still score about the error of the origin it starts from; the better of the anchor and the "
                  "EKF-filtered position is the floor a noisy feed sets (`model_export.evaluation.evaluate.anchor_errors`)."]
        for m, floor in fc.get("fleet_floor_over_clean", {}).items():
            lines.append(f"For {m}, that floor alone is {floor:.2f}× its clean 2 Hz minADE on the fleet feed.")
    return lines


def write_report(res: dict[str, Any], out: Path) -> Path:
    """``out/evaluation.md`` with ``evaluation_table.png`` and ``reliability.png``."""
    _plot_table(res, out / "evaluation_table.png")
    has_rel = _plot_reliability(res, out / "reliability.png")
    lines = ["# Evaluation", ""]
    if res.get("measured"):
        m = res["measured"]
        lines += [f"Measured {m['date_utc']} on {m['machine']}: `{m['command']}`.", ""]
    lines += [f"Raster `{res['raster_preset']}`; horizon 6 s at 2 Hz; models fed "
             + ("their own drive side (other-side sites mirrored, as the service does)" if res["drive_side"] == "model"
                else f"drive side `{res['drive_side']}`") + ". "
             f"Miss = the best mode's final error > {res['miss_threshold_m']:g} m (Argoverse). Waymo miss: no mode within "
             "the lateral / longitudinal thresholds (1.0 / 2.0 m at 3 s, 2.2 / 4.4 m at 6 s, scaled 0.5–1.0 by the initial "
             "speed); soft mAP per manoeuvre class, averaged. ECE: top-mode probability against how often the top mode "
             "is the best (lowest ADE) one. Junction coverage: at junctions, the share of samples where some mode leaves "
             "the junction by the branch the vehicle took (`model_export/evaluation/places.py`). Off-road: modes whose path leaves "
             "drivable ground, and those still carrying probability after the service's filter.", ""]
    if res.get("checks"):
        lines += ["## Targets", "", "| check | value | target | met |", "|---|---|---|---|"]
        for k, c in res["checks"].items():
            lines.append(f"| {k} | {c['value']:.3f} | {c['target']:g} | {'yes' if c['met'] else '**no**'} |")
        lines.append("")
    for key in ("test", "real"):
        if key not in res:
            continue
        part = res[key]
        lines += [f"## {_titles(res)[key].capitalize()}", "",
                  f"Sites: {', '.join(part['sites'][:12])}{' …' if len(part['sites']) > 12 else ''} ({len(part['sites'])} sites, "
                  f"{part['samples']} samples, dataset `{part['dataset_hash'][:16]}`). Places: "
                  + ", ".join(f"{k} {v}" for k, v in part["places"].items()) + ".", ""]
        lines += set_tables(part)
        if f"feeds_{key}" in res:
            lines += ["", "### Per input-quality class, the same windows re-fed (minADE m, × clean 2 Hz)", "",
                      "clean_2hz: the logged states on the 2 Hz grid with accel and yaw rate; 1hz: 1 Hz updates; "
                      "no_derivatives: 2 Hz without accel or yaw rate; fleet: 1 Hz, 1 m position noise, 0.02 rad course "
                      "noise, 0.2 m/s speed noise, no accel or yaw rate (`model_export/data/feedclass.py`).", ""]
            lines += _feeds_table(res[f"feeds_{key}"])
        lines.append("")
    if has_rel:
        lines += ["## Calibration", "", "![reliability](reliability.png)", ""]
        for key in ("test", "real"):
            for m, c in res.get(key, {}).get("calibration", {}).items():
                row: dict[str, Any] = next((r for r in res[key]["rows"] if r["method"] == m), {})
                motion = row.get("ece_by_motion") or {}
                split = ", ".join(f"{lab} {d['ece']:.3f} ({d['samples']} samples)" for lab, d in motion.items()
                                         if d["ece"] is not None) if motion else ""
                lines.append(f"- {m}, {_titles(res)[key]}: ECE {c['ece']:.3f}, mean top probability "
                             f"{c['mean_top_probability']:.3f}, top mode is the best in {c['top_is_best_rate']:.3f}"
                             + (f"; by the newest speed (stationary ≤ {STATIONARY_SPEED_MPS:g} m/s): {split}" if split else ""))
        lines.append("")
    st = res.get("stability")
    if st:
        lines += ["## Stability", "", "| perturbation of the newest state | median endpoint shift (m) | p99 (m) | "
                  "top-mode flips | median top-probability change |", "|---|---|---|---|---|"]
        for case, d in st["perturbation"].items():
            if isinstance(d, dict):
                lines.append(f"| {case} | {d['endpoint_shift_median_m']:.4f} | {d['endpoint_shift_p99_m']:.4f} | "
                             f"{d['top_mode_flips']:.2%} | {d['top_probability_change_median']:.4f} |")
        c = st.get("consecutive")
        if c and c.get("pairs"):
            lines += ["", f"Consecutive predictions 0.5 s apart ({c['pairs']} pairs): the top mode's position at the common "
                      f"last time moves by {c['top_mode_shift_median_m']:.2f} m (median; p90 {c['top_mode_shift_p90_m']:.2f} m) "
                      f"while the vehicle moves {c['vehicle_moved_median_m']:.2f} m; the newer prediction's error there is "
                      f"{c['error_improvement_median_m']:.2f} m smaller (median)."]
        lines.append("")
    lines += ["## Figures", "", "![table](evaluation_table.png)", "",
              "Raster the model saw; ground truth green; modes blue, darker = likelier; dashed orange with a cross = mode "
              "the drivable filter zeroes.", ""]
    for key in ("test", "real"):
        lines += [f"![{f}](figures/{f})" for f in res.get(key, {}).get("figures", [])]
    path = out / "evaluation.md"
    path.write_text("\n".join(lines) + "\n")
    return path
