"""Synthetic mmBody: a procedural SMPL-X body posed by smplx, seen by an Arbe-like radar."""

from .radar import RadarConfig
from .write import SynthConfig, procedural_body_model, synthesize

__all__ = ["RadarConfig", "SynthConfig", "procedural_body_model", "synthesize"]
