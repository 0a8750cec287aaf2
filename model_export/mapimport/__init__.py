"""Real maps in: a mine's drone-survey drivable mask or its fleet system's road network → the map contract.

``python -m model_export.mapimport mask ...`` and ``python -m model_export.mapimport network ...`` write one
``<site_id>.geojson`` (the contract :mod:`service.maps` loads) and validate it exactly as the service does.
"""
