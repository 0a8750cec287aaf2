"""Procedural open-pit mine sites and human driving on them."""
