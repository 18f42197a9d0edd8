"""Fitting and evaluating: the per-task configurations, the pipeline that fits every method on
deployment arrays, and evaluation in simulation.
"""
