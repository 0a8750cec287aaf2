"""The site map file contract (``docs/design.md`` §Map contract): the pydantic models of ``maps/<site_id>.geojson``.

One definition, used twice: :func:`service.maps.parse_site_map` validates the document's envelope (its ``type``,
the ``site`` member, each feature's ``type``, ``properties.class`` and geometry ``type``) with these models, and
``schemas/site_map.schema.json`` is generated from :class:`SiteMapFile`. The coordinates are the one part the
loader checks itself (:func:`service.maps._ring_positions`): a surveyed map holds millions of positions, checked
in chunks of vectorised passes that let other threads run, naming the first bad vertex; the schema states the same
rules (positions [lon, lat] in range, rings of at least 4 closed positions) for clients.
"""

from __future__ import annotations

import re
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

SITE_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


Position = Annotated[list[float], Field(min_length=2, max_length=3, description="[lon, lat] degrees (an altitude is ignored).")]
LinearRing = Annotated[list[Position], Field(min_length=4, description="Closed ring: first position == last.")]


class PolygonGeometry(BaseModel):
    type: Literal["Polygon"]
    coordinates: list[LinearRing] = Field(min_length=1, description="Exterior ring, then holes.")


class MultiPolygonGeometry(BaseModel):
    type: Literal["MultiPolygon"]
    coordinates: list[Annotated[list[LinearRing], Field(min_length=1)]] = Field(min_length=1)


class FeatureProperties(BaseModel):
    model_config = ConfigDict(extra="allow", populate_by_name=True)

    class_: Literal["drivable", "non_drivable"] = Field(
        alias="class", description="Drivable ground = union of 'drivable' minus union of 'non_drivable' (berms, islands, stockpiles)."
    )
    name: str | None = None


class MapFeature(BaseModel):
    model_config = ConfigDict(extra="allow")

    type: Literal["Feature"]
    properties: FeatureProperties
    geometry: PolygonGeometry | MultiPolygonGeometry = Field(discriminator="type")


class MapOrigin(BaseModel):
    lon: float = Field(ge=-180.0, le=180.0, allow_inf_nan=False, description="Origin of the site frame, longitude degrees.")
    lat: float = Field(ge=-90.0, le=90.0, allow_inf_nan=False, description="Origin of the site frame, latitude degrees.")


class MapSite(BaseModel):
    id: str = Field(pattern=SITE_ID_RE.pattern, description="Site id (letters, digits, '_', '.', '-'; at most 64).")
    name: str | None = Field(default=None, description="Display name (defaults to the id).")
    origin: MapOrigin
    drive_side: Literal["right", "left"] = "right"
    version: str | None = Field(
        default=None, min_length=1, max_length=100,
        description="Optional: the mine's own version of this map (e.g. a survey date, '2026-12-17a'). Answers carry "
        "it beside the file's sha256 (map_version), and a request may name either.")
    style: Literal["road", "pad"] | None = Field(
        default=None, description="Optional, informational: how a generated site was drawn ('road': road-dominated; "
        "'pad': shaped by large loading and dump areas). The service ignores it; dataset splits are stratified by it.")


class SiteMapFile(BaseModel):
    """``maps/<site_id>.geojson``: a GeoJSON FeatureCollection (RFC 7946, lon/lat) with the foreign member ``site``.

    :func:`service.maps.load_site_map` checks the envelope with :class:`MapEnvelope` (the same field models) and the
    coordinates itself, then validity and areas.
    """

    model_config = ConfigDict(extra="allow")

    type: Literal["FeatureCollection"]
    site: MapSite
    features: list[MapFeature] = Field(min_length=1)


class GeometryEnvelope(BaseModel):
    model_config = ConfigDict(extra="allow")

    type: Literal["Polygon", "MultiPolygon"]
    coordinates: Annotated[list[Any], Field(min_length=1)]


class FeatureEnvelope(BaseModel):
    """A feature as the loader checks it: everything but the coordinates (see the module docstring)."""

    model_config = ConfigDict(extra="allow")

    type: Literal["Feature"]
    properties: FeatureProperties
    geometry: GeometryEnvelope


class MapEnvelope(BaseModel):
    """The document as the loader checks it before reading the geometry."""

    model_config = ConfigDict(extra="allow")

    type: Literal["FeatureCollection"]
    site: MapSite
    features: list[Any]
