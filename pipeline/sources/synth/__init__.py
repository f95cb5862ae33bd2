"""Synthetic driving logs (the embedded default dataset): procedural maps, IDM traffic, an expert ego, a camera.

The ``dawam-pipeline synth`` stage is :mod:`pipeline.stages.synth`.
"""

from __future__ import annotations

from pipeline.sources.synth.generate import SCENARIOS, SynthConfig, generate_log, scenario_for, simulate

__all__ = ["SCENARIOS", "SynthConfig", "generate_log", "scenario_for", "simulate"]
