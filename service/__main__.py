"""``python -m service``: until the prediction API lands, render a sample raster of the default site."""

from __future__ import annotations

import sys
from pathlib import Path

from service.render import main as render_main


def main() -> int:
    maps = Path(__file__).resolve().parents[1] / "maps" / "demo-pit.geojson"
    return render_main(["--map", str(maps), "--x", "-250", "--y", "-5", "--heading", "0.1", "--out", "sample_raster.png",
                        "--site-png", "sample_site.png"])


if __name__ == "__main__":
    sys.exit(main())
