"""Experiment pipelines (the papers' tables end to end), importable so `wmplan quickstart` and
the launcher scripts in experiments/ share them."""
