"""Scenes: the built-in scenes, TOML and SPlisHSPlasH scene files, mesh obstacles, emitters."""

from .builtin import SCENES, Scene, dam_break, make_scene

__all__ = ["SCENES", "Scene", "dam_break", "make_scene"]
