"""Write ``reports/training.md`` and ``reports/training_curves.png`` from training logs (``log.jsonl``).

    python tools/training_report.py --runs runs/e10 --probes runs/probe --out reports

``--runs`` holds the Table 1 runs (``m1``, ``m2``, ``m3``, ``m5``: one ``log.jsonl`` each);
``--probes`` the short recipe and preset probes (any sub-folder with a ``log.jsonl``). The
report lists each run's recipe, epochs, throughput and validation metrics per epoch, and the
probes side by side (what the learning rate and the raster preset were chosen on).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any


def read_log(path: Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """(the first leg's start record, with ``legs`` added: every start/resume record; the epoch records).

    A resumed run logs one ``resume`` record per leg; a leg that found nothing to do (its epochs already
    spent) is left out of ``legs``. Epoch records are de-duplicated by epoch number, the last one winning.
    """
    legs: list[dict[str, Any]] = []
    by_epoch: dict[int, dict[str, Any]] = {}
    for line in path.read_text().splitlines():
        rec = json.loads(line)
        if rec.get("event") in ("start", "resume"):
            legs.append(rec)
        elif rec.get("event") == "end" and str(rec.get("reason", "")).startswith("nothing to do") and legs:
            legs.pop()
        elif rec.get("event") == "epoch":
            by_epoch[int(rec["epoch"])] = rec
    start = dict(legs[0]) if legs else {}
    start["legs"] = legs
    return start, [by_epoch[k] for k in sorted(by_epoch)]


def _recipe(start: dict[str, Any]) -> str:
    c = start.get("train_config", {})
    preset = Path(c.get("data", "")).name or "?"
    legs = start.get("legs", [])
    if len(legs) > 1:
        parts = [f"epochs {legs[0]['train_config'].get('epochs')} ({legs[0]['train_config'].get('threads')} thread(s))"]
        for leg in legs[1:]:
            lc = leg["train_config"]
            parts.append(f"resumed at epoch {leg.get('epoch')} with --epochs {lc.get('epochs')} "
                         f"({lc.get('threads')} thread(s); the lr follows the {lc.get('epochs')}-epoch cosine from there)")
        schedule = "; ".join(parts)
    else:
        schedule = f"epochs {c.get('epochs')}, {c.get('threads')} thread(s)"
    angle = c.get("angle_threshold_deg")
    selection = f", best mode within {angle:g}° then by ADE" if angle is not None and angle < 180 else (
        ", best mode by ADE alone" if angle is not None else "")
    return (f"preset `{preset}`, M = {c.get('modes')}, width {c.get('width_mult')}, hidden {c.get('hidden')}, "
            f"batch {c.get('batch')}, AdamW peak lr {c.get('lr'):g} {c.get('schedule')}, seed {c.get('seed')}"
            f"{selection}, {schedule}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=Path, required=True)
    ap.add_argument("--probes", type=Path, default=None)
    ap.add_argument("--out", type=Path, default=Path("reports"))
    a = ap.parse_args()
    runs = {d.name: read_log(d / "log.jsonl") for d in sorted(a.runs.iterdir()) if (d / "log.jsonl").is_file()}
    probes = {}
    if a.probes is not None and a.probes.is_dir():
        probes = {d.name: read_log(d / "log.jsonl") for d in sorted(a.probes.iterdir()) if (d / "log.jsonl").is_file()}
    lines = ["# Training", "", f"Logs: `{a.runs}` (Table 1 models)" + (f", `{a.probes}` (probes)" if probes else "") + ".",
             "Validation on at most 3000 samples of the validation sites after every epoch; `best.pt` is the epoch "
             "with the lowest val minADE.", ""]
    for name, (start, epochs) in runs.items():
        lines += [f"## {name}", "", _recipe(start) + ".", "",
                  "| epoch | lr at end | train loss | val minADE (m) | val minFDE (m) | val miss rate | samples/s | elapsed (min) |",
                  "|---|---|---|---|---|---|---|---|"]
        for e in epochs:
            lines.append(f"| {e['epoch']} | {e['lr']:.2e} | {e['train_loss']:.3f} | {e['val_min_ade']:.3f} | "
                         f"{e['val_min_fde']:.3f} | {e['val_miss_rate']:.3f} | {e['samples_per_s']:.0f} | "
                         f"{e['elapsed_s'] / 60:.1f} |")
        lines.append("")
    if probes:
        lines += ["## Probes", "",
                  "One epoch each (warm-up + cosine over that one epoch), M = 5, the same data and seed: what the "
                  "learning rate and the raster preset were chosen on.", "",
                  "| probe | preset | peak lr | val minADE (m) | val minFDE (m) | val miss rate | samples/s |",
                  "|---|---|---|---|---|---|---|"]
        for name, (start, epochs) in probes.items():
            if not epochs:
                continue
            c, e = start.get("train_config", {}), epochs[-1]
            lines.append(f"| {name} | `{Path(c.get('data', '')).name}` | {c.get('lr'):g} | {e['val_min_ade']:.3f} | "
                         f"{e['val_min_fde']:.3f} | {e['val_miss_rate']:.3f} | {e['samples_per_s']:.0f} |")
        lines.append("")
    a.out.mkdir(parents=True, exist_ok=True)
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(7, 4))
        for name, (_, epochs) in runs.items():
            ax.plot([e["epoch"] for e in epochs], [e["val_min_ade"] for e in epochs], marker="o", label=name)
        ax.set_xlabel("epoch")
        ax.set_ylabel("val minADE (m)")
        ax.grid(alpha=0.3)
        ax.legend()
        fig.tight_layout()
        fig.savefig(a.out / "training_curves.png", dpi=110)
        lines[4:4] = ["![validation minADE per epoch](training_curves.png)", ""]
    except ImportError:
        pass
    (a.out / "training.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {a.out / 'training.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
