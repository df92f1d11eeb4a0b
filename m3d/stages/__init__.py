"""Stages: plain functions from checkpoint(s), config and prior to a checkpoint.

A stage knows nothing of click, paths or printing; it reports progress through a callback.
"""
