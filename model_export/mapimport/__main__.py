"""``python -m model_export.mapimport {mask,network} ...``: a real mine's map → ``<site_id>.geojson``."""

from __future__ import annotations

import sys

USAGE = """usage: python -m model_export.mapimport {mask,network} ... (--help after either for its options)

  mask     a drone-survey drivable mask (PNG or GeoTIFF, white = drivable) -> the map contract
  network  road centre lines with a width (GeoJSON LineStrings with width_m, or OSM XML ways with width) -> the map contract
"""


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] not in ("mask", "network"):
        print(USAGE, file=sys.stderr)
        return 2
    import importlib

    module = importlib.import_module(f"model_export.mapimport.{args[0]}")
    return int(module.main(args[1:]))


if __name__ == "__main__":
    sys.exit(main())
