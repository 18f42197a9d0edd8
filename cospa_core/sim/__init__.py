"""Simulation: many MuJoCo simulations stepped together, episodes played on them as a robot would
record them, and videos.
"""
